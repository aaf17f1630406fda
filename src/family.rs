//! Scene families: ranges a scene is drawn from, with a seed (`scenarios/family.toml`). Each
//! drawn scene is a scenario file of its own, so a scene that fails can be rerun alone.
//!
//! A scene is drawn in three steps: the install place and the crawl path (redrawn until the
//! planner keeps every claw on the sheet), the camera relative to where that path goes (its
//! centre anywhere in the channel head within the ranges, the optical axis near the path), and
//! the image formation and faults. A scene whose camera does not see all four markers at
//! install is drawn again: the operator installs the robot where the camera sees it.

use anyhow::{anyhow, bail, Context as _, Result};
use serde::Deserialize;
use sgloc_sim::rng::Rng;
use std::path::{Path, PathBuf};

/// A closed range drawn uniformly.
type Range = [f64; 2];

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Family {
    pub name: String,
    pub seed: u64,
    pub camera: CameraRanges,
    pub render: RenderRanges,
    pub path: PathRanges,
    #[serde(default)]
    pub sheet: SheetRanges,
    #[serde(default)]
    pub faults: FaultRanges,
    #[serde(default)]
    pub surface: SurfaceRanges,
    /// The sheets the scenes are drawn on, scene k on layout k mod n (none: Hualong One's with
    /// the paper's robot, installed and stepped as `[path]` says).
    #[serde(default)]
    pub layouts: Vec<Layout>,
    /// The family file's folder (layouts' site files are relative to it).
    #[serde(skip)]
    dir: PathBuf,
}

/// A steam generator the family draws scenes on (`[[layouts]]`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    pub name: String,
    /// A file holding a `[site]` table (robot, sheet, numbering), relative to the family file;
    /// the scene and the pipeline that plays it get the same.
    pub site: String,
    /// Claw 3's install tube, the sheet's `[row, col]` ranges; the other claws stand where the
    /// robot's claw pattern puts them.
    pub install_row: [i32; 2],
    pub install_col: [i32; 2],
    /// The crawl steps a path leg may take, the sheet's `[rows, cols]` a cycle (each a move
    /// the robot's legs reach that keeps its claws in tubes).
    pub steps: Vec<[i32; 2]>,
}

/// A layout read: its `[site]` table (paths absolute), the lattice, the robot.
struct LayoutSite {
    table: toml::Table,
    lattice: sgloc_geometry::tubesheet::Lattice,
    robot: sgloc_geometry::robot::RobotModel,
}

impl Layout {
    fn read(&self, dir: &Path) -> Result<LayoutSite> {
        let path = dir.join(&self.site);
        let table = crate::harness::site_of(&path)?.ok_or_else(|| {
            anyhow!(
                "layout `{}`: {} has no [site] table",
                self.name,
                path.display()
            )
        })?;
        let spec: sgloc_geometry::site::SiteSpec = table
            .clone()
            .try_into()
            .map_err(|e| anyhow!("layout `{}`: {}: [site]: {e}", self.name, path.display()))?;
        let resolve = |p: &str| PathBuf::from(p);
        let site = spec
            .load(&resolve)
            .map_err(|e| anyhow!("layout `{}`: {}: {e}", self.name, path.display()))?;
        let lattice = spec.lattice().ok_or_else(|| {
            anyhow!(
                "layout `{}`: {}: the simulator needs the sheet's lattice",
                self.name,
                path.display()
            )
        })?;
        Ok(LayoutSite {
            table,
            lattice,
            robot: site.robot,
        })
    }
}

/// What the sheet's face shows besides its tubes (the scenario's `[sheet.surface]`), each
/// drawn uniformly in its range; a family without the table draws clean, matte sheets.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurfaceRanges {
    /// The share of scenes whose sheet shows any of it.
    pub share: f64,
    pub weld_crown_mm: Range,
    pub stain_contrast: Range,
    pub droplets_per_m2: Range,
    pub gloss: Range,
    pub plug_albedo: Range,
    pub plug_gloss: Range,
    /// How far the plugs' heads stand out of the sheet, mm ([0, 0] unless given: flush).
    pub plug_proud_mm: Range,
}

/// The sheet: a tube map with a share of its tubes plugged (none by default: the layout).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SheetRanges {
    /// The share of scenes whose sheet is a tube map with plugged tubes.
    pub map_share: f64,
    /// The share of such a sheet's tubes that are plugged (never a claw's along the path).
    pub plugged_share: Range,
    /// How many of such a sheet's cells hold a stay (a tie rod, threaded into the sheet's far
    /// face: no tube, plain sheet from the water chamber) instead of a tube; never a claw's.
    pub stay_cells: Range,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraRanges {
    /// Image sizes, `[width, height]`, one drawn per scene.
    pub resolutions: Vec<[u32; 2]>,
    pub hfov_deg: Range,
    /// Each axis of the principal point's offset from the image centre, px.
    pub principal_offset_px: Range,
    /// OpenCV's k1 and k2; p1 and p2 each within `tangential`.
    pub k1: Range,
    pub k2: Range,
    pub tangential: Range,
    /// How far below the sheet the camera's centre is, mm.
    pub below_sheet_mm: Range,
    /// How far, along the sheet, the camera's centre is from the centre of the robot's path
    /// (any direction; the channel head's wall bounds it): the camera looks obliquely.
    pub off_path_mm: Range,
    /// How far from the path's centre the optical axis meets the sheet, mm.
    pub aim_off_path_mm: Range,
    /// Each axis of the head's creep per cycle, and its repeatability, degrees.
    pub creep_deg_per_cycle: Range,
    pub repeatability_deg: Range,
    /// The camera's roll about its optical axis, degrees (unset: none). Drawn from a stream of
    /// its own, so a family without it draws the scenes it drew before.
    #[serde(default)]
    pub roll_deg: Option<Range>,
    /// Fisheye lenses (`cv::fisheye`'s projection) on a share of the scenes, in place of the
    /// standard lens drawn above (unset: none). Drawn from a stream of their own.
    #[serde(default)]
    pub fisheye: Option<FisheyeRanges>,
}

/// A fisheye lens: its field across the image's centre row and its first two coefficients.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FisheyeRanges {
    pub share: f64,
    pub hfov_deg: Range,
    pub k1: Range,
    pub k2: Range,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderRanges {
    pub defocus_sigma_px: Range,
    pub read_noise_dn: Range,
    pub exposure: Range,
    pub ambient: Range,
    /// How far the lamp is from the camera, mm (any direction across the sheet's plane).
    pub lamp_offset_mm: Range,
    /// The share of scenes whose frames pass through JPEG, and its quality.
    pub jpeg_share: f64,
    pub jpeg_quality: [u32; 2],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathRanges {
    /// Claw 3's install tube (the lowest row, lowest column of the four), `[row, col]` ranges.
    pub install_row: [i32; 2],
    pub install_col: [i32; 2],
    /// Crawl cycles per scene, and legs of the path they are split into (each leg one step,
    /// `[0, ±4]` or `[±2, 0]` tubes a cycle).
    pub cycles: [u32; 2],
    pub legs: [u32; 2],
    /// Frames per leg swing (0: a leg is seen only anchored).
    pub leg_swing_frames: u32,
    /// Simulated time between frames, ms.
    pub frame_interval_ms: u64,
}

/// The share of scenes with each fault.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultRanges {
    pub cable_share: f64,
    pub marker_shift_share: f64,
    pub camera_pan_share: f64,
    /// The commanded pan and tilt of a `camera_pan`, each axis, degrees (either sign).
    pub camera_pan_deg: Range,
}

/// A drawn scene: its scenario file and what it was drawn with.
#[derive(Debug, Clone)]
pub struct Scene {
    pub index: u32,
    pub path: PathBuf,
    /// The shortest side of a marker at install, px (what identification rests on).
    pub smallest_marker_px: f64,
    pub summary: String,
    /// The layout's name (`hualong_one` for a family without layouts).
    pub layout: String,
}

impl Family {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read family {}", path.display()))?;
        let de =
            toml::Deserializer::parse(&text).map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let mut family: Family = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            anyhow!(
                "{}: field `{field}`: {}",
                path.display(),
                e.into_inner().message()
            )
        })?;
        family.dir = path.parent().unwrap_or(Path::new("")).to_path_buf();
        family
            .validate()
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        for (k, layout) in family.layouts.iter().enumerate() {
            layout
                .read(&family.dir)
                .map_err(|e| anyhow!("{}: field `layouts[{k}].site`: {e:#}", path.display()))?;
            if layout.steps.is_empty()
                || layout.install_row[0] > layout.install_row[1]
                || layout.install_col[0] > layout.install_col[1]
            {
                bail!("{}: field `layouts[{k}]`: give at least one step and [low, high] install ranges", path.display());
            }
        }
        Ok(family)
    }

    fn validate(&self) -> Result<()> {
        let ranges: [(&str, Range); 28] = [
            ("camera.hfov_deg", self.camera.hfov_deg),
            (
                "camera.principal_offset_px",
                self.camera.principal_offset_px,
            ),
            ("camera.k1", self.camera.k1),
            ("camera.k2", self.camera.k2),
            ("camera.tangential", self.camera.tangential),
            ("camera.below_sheet_mm", self.camera.below_sheet_mm),
            ("camera.off_path_mm", self.camera.off_path_mm),
            ("camera.aim_off_path_mm", self.camera.aim_off_path_mm),
            (
                "camera.creep_deg_per_cycle",
                self.camera.creep_deg_per_cycle,
            ),
            ("camera.repeatability_deg", self.camera.repeatability_deg),
            ("render.defocus_sigma_px", self.render.defocus_sigma_px),
            ("render.read_noise_dn", self.render.read_noise_dn),
            ("render.exposure", self.render.exposure),
            ("render.ambient", self.render.ambient),
            ("render.lamp_offset_mm", self.render.lamp_offset_mm),
            ("faults.camera_pan_deg", self.faults.camera_pan_deg),
            ("path.install_row", self.path.install_row.map(f64::from)),
            ("path.install_col", self.path.install_col.map(f64::from)),
            ("path.cycles", self.path.cycles.map(f64::from)),
            ("sheet.plugged_share", self.sheet.plugged_share),
            ("sheet.stay_cells", self.sheet.stay_cells),
            ("surface.weld_crown_mm", self.surface.weld_crown_mm),
            ("surface.stain_contrast", self.surface.stain_contrast),
            ("surface.droplets_per_m2", self.surface.droplets_per_m2),
            ("surface.gloss", self.surface.gloss),
            ("surface.plug_albedo", self.surface.plug_albedo),
            ("surface.plug_gloss", self.surface.plug_gloss),
            ("surface.plug_proud_mm", self.surface.plug_proud_mm),
        ];
        for (field, [lo, hi]) in ranges {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                bail!("field `{field}`: [low, high] with low <= high, got [{lo}, {hi}]");
            }
        }
        if self.sheet.stay_cells[0] < 0.0 {
            bail!(
                "field `sheet.stay_cells`: a number of cells, at least 0, got {:?}",
                self.sheet.stay_cells
            );
        }
        if let Some(f) = &self.camera.fisheye {
            for (field, [lo, hi]) in [
                ("camera.fisheye.hfov_deg", f.hfov_deg),
                ("camera.fisheye.k1", f.k1),
                ("camera.fisheye.k2", f.k2),
            ] {
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    bail!("field `{field}`: [low, high] with low <= high, got [{lo}, {hi}]");
                }
            }
            if !((0.0..=1.0).contains(&f.share) && f.hfov_deg[0] >= 10.0 && f.hfov_deg[1] <= 150.0)
            {
                bail!("field `camera.fisheye`: a share in 0..=1 and fields of 10-150 degrees, got share {} and {:?}", f.share, f.hfov_deg);
            }
        }
        if self.camera.resolutions.is_empty() {
            bail!("field `camera.resolutions`: at least one [width, height]");
        }
        if self.path.cycles[0] == 0
            || self.path.legs[0] == 0
            || self.path.legs[0] > self.path.legs[1]
        {
            bail!("field `path.cycles` / `path.legs`: at least one cycle in at least one leg");
        }
        for (field, share) in [
            ("render.jpeg_share", self.render.jpeg_share),
            ("faults.cable_share", self.faults.cable_share),
            ("faults.marker_shift_share", self.faults.marker_shift_share),
            ("faults.camera_pan_share", self.faults.camera_pan_share),
            ("sheet.map_share", self.sheet.map_share),
            ("surface.share", self.surface.share),
            ("sheet.plugged_share", self.sheet.plugged_share[0]),
            ("sheet.plugged_share", self.sheet.plugged_share[1]),
        ] {
            if !(0.0..=1.0).contains(&share) {
                bail!("field `{field}`: a share in 0..=1, got {share}");
            }
        }
        Ok(())
    }

    /// Scene `index` drawn and written into `dir` as `<family>-<index>.toml`.
    pub fn draw(&self, index: u32, dir: &Path) -> Result<Scene> {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut rng = Rng::new(self.seed, &format!("{}/{index}", self.name));
        let mut why = String::new();
        for attempt in 0..50 {
            match self.try_draw(index, &mut rng, dir)? {
                Ok((text, smallest_marker_px, summary)) => {
                    let path = dir.join(format!("{}-{index:04}.toml", self.name));
                    let header = format!(
                        "# Scene {index} of family `{}` (seed {}), drawn at attempt {attempt}: {summary}\n",
                        self.name, self.seed
                    );
                    std::fs::write(&path, header + &text)
                        .with_context(|| format!("cannot write {}", path.display()))?;
                    let layout = if self.layouts.is_empty() {
                        "hualong_one".to_owned()
                    } else {
                        self.layouts[index as usize % self.layouts.len()]
                            .name
                            .clone()
                    };
                    return Ok(Scene {
                        index,
                        path,
                        smallest_marker_px,
                        summary,
                        layout,
                    });
                }
                Err(reason) => why = reason,
            }
        }
        bail!(
            "family `{}`, scene {index}: no scene in 50 draws ({why})",
            self.name
        )
    }

    /// One draw: the scenario's text, the smallest marker side at install and a one-line
    /// summary, or why the draw is not a scene. A drawn tube map is written into `dir`.
    fn try_draw(
        &self,
        index: u32,
        rng: &mut Rng,
        dir: &Path,
    ) -> Result<std::result::Result<(String, f64, String), String>> {
        let uniform = |rng: &mut Rng, [lo, hi]: Range| lo + (hi - lo) * rng.uniform();
        let int = |rng: &mut Rng, [lo, hi]: [i32; 2]| {
            lo + ((f64::from(hi - lo + 1) * rng.uniform()) as i32).min(hi - lo)
        };
        let signed = |rng: &mut Rng, r: Range| {
            if rng.uniform() < 0.5 {
                -uniform(rng, r)
            } else {
                uniform(rng, r)
            }
        };
        let p = &self.path;
        // The scene's steam generator: scene k on layout k mod n (none: Hualong One's).
        let layout =
            (!self.layouts.is_empty()).then(|| &self.layouts[index as usize % self.layouts.len()]);
        let site = layout.map(|l| l.read(&self.dir)).transpose()?;
        let (install_row, install_col) = layout.map_or((p.install_row, p.install_col), |l| {
            (l.install_row, l.install_col)
        });
        // The path: claw 3 at its install tube, the robot's fixed pattern for the others.
        let (row, col) = (int(rng, install_row), int(rng, install_col));
        let cycles = int(rng, [p.cycles[0] as i32, p.cycles[1] as i32]) as u32;
        let legs = (int(rng, [p.legs[0] as i32, p.legs[1] as i32]) as u32).min(cycles);
        let mut path = String::new();
        for leg in 0..legs {
            let n = cycles / legs + u32::from(leg < cycles % legs);
            let (rows, cols) = match layout {
                Some(l) => {
                    let [r, c] = l.steps
                        [((rng.uniform() * l.steps.len() as f64) as usize).min(l.steps.len() - 1)];
                    (r, c)
                }
                None => match (rng.uniform() * 4.0) as u32 {
                    0 => (0, 4),
                    1 => (0, -4),
                    2 => (2, 0),
                    _ => (-2, 0),
                },
            };
            path += &format!("[[path]]\nrows = {rows}\ncols = {cols}\ncycles = {n}\n\n");
        }
        let install = match &site {
            None => format!(
                "[install]\ntubes = [[{}, {}], [{}, {}], [{row}, {col}], [{row}, {}]]\n\n",
                row + 5,
                col + 18,
                row + 5,
                col,
                col + 18
            ),
            Some(site) => {
                // Each claw where the robot's pattern puts it from claw 3.
                let claw3 = site.robot.claw(3).ok_or_else(|| {
                    anyhow!(
                        "layout `{}`: the robot has no claw 3",
                        layout.map_or("", |l| &l.name)
                    )
                })?;
                let origin = site
                    .lattice
                    .lattice_centre(sgloc_geometry::TubeId { row, col });
                let open = sgloc_geometry::tubesheet::Lattice {
                    outline: None,
                    ..site.lattice.without_exclusions()
                };
                let tubes: Vec<String> = site
                    .robot
                    .claws
                    .iter()
                    .map(|c| {
                        let at = origin
                            + nalgebra::Vector2::new(
                                c.pattern_mm[0] - claw3.pattern_mm[0],
                                c.pattern_mm[1] - claw3.pattern_mm[1],
                            );
                        let t = open
                            .snap(&at)
                            .expect("a lattice without an outline has a tube everywhere")
                            .tube;
                        format!("[{}, {}]", t.row, t.col)
                    })
                    .collect();
                format!("[install]\ntubes = [{}]\n\n", tubes.join(", "))
            }
        };
        let site_text = match &site {
            Some(site) => {
                let mut file = toml::Table::new();
                file.insert("site".into(), toml::Value::Table(site.table.clone()));
                format!("{}\n", toml::to_string(&file)?)
            }
            None => String::new(),
        };
        let gait = format!(
            "[gait]\nleg_swing_frames = {}\nframe_interval_ms = {}\n\n",
            p.leg_swing_frames, p.frame_interval_ms
        );
        // Where the path goes, planned with the default camera (the plan does not depend on it).
        let probe = format!("name = \"probe\"\n{install}{gait}{path}{site_text}");
        let sim = match sgloc_sim::Simulator::new(&probe, "drawn path") {
            Ok(sim) => sim,
            Err(e) => return Ok(Err(format!("path: {e:#}"))),
        };
        let claws: Vec<(f64, f64)> = (0..sim.frame_count())
            .filter_map(|i| sim.truth(i).ok())
            .flat_map(|t| t.claws.into_iter().map(|c| (c.x_mm, c.y_mm)))
            .collect();
        let n = claws.len().max(1) as f64;
        let centre = (
            claws.iter().map(|c| c.0).sum::<f64>() / n,
            claws.iter().map(|c| c.1).sum::<f64>() / n,
        );
        // The camera: anywhere in the channel head within the ranges, aimed near the path.
        let c = &self.camera;
        let [width, height] = c.resolutions
            [((rng.uniform() * c.resolutions.len() as f64) as usize).min(c.resolutions.len() - 1)];
        let heading = rng.uniform() * std::f64::consts::TAU;
        let off = uniform(rng, c.off_path_mm);
        let position = [
            centre.0 + off * heading.cos(),
            centre.1 + off * heading.sin(),
            -uniform(rng, c.below_sheet_mm),
        ];
        let aim_heading = rng.uniform() * std::f64::consts::TAU;
        let aim = uniform(rng, c.aim_off_path_mm);
        let look_at = [
            centre.0 + aim * aim_heading.cos(),
            centre.1 + aim * aim_heading.sin(),
            0.0,
        ];
        // Inside the channel head (a hemisphere on the sheet) and on the robot's side of the
        // divider plate, with room for the camera's mount.
        let sheet = &sim.session.world.sheet;
        let bowl = sheet.centre();
        let from_bowl =
            ((position[0] - bowl.x).powi(2) + (position[1] - bowl.y).powi(2) + position[2].powi(2))
                .sqrt();
        if from_bowl > sheet.shell_radius_mm - 150.0 || position[1] < sheet.lane_y_mm() + 150.0 {
            return Ok(Err(format!(
                "the camera at {position:.0?} is outside the channel head"
            )));
        }
        let hfov = uniform(rng, c.hfov_deg);
        let camera = format!(
            "[camera]\nwidth_px = {width}\nheight_px = {height}\nhfov_deg = {hfov:.3}\nprincipal_offset_px = [{:.2}, {:.2}]\n\
             distortion = [{:.5}, {:.5}, {:.6}, {:.6}, 0.0]\nposition_mm = [{:.1}, {:.1}, {:.1}]\nlook_at_mm = [{:.1}, {:.1}, 0.0]\n\
             pan_tilt_repeatability_deg = {:.4}\npan_tilt_creep_deg_per_cycle = [{:.5}, {:.5}]\n\n",
            signed(rng, c.principal_offset_px),
            signed(rng, c.principal_offset_px),
            uniform(rng, c.k1),
            uniform(rng, c.k2),
            signed(rng, c.tangential),
            signed(rng, c.tangential),
            position[0],
            position[1],
            position[2],
            look_at[0],
            look_at[1],
            uniform(rng, c.repeatability_deg),
            signed(rng, c.creep_deg_per_cycle),
            signed(rng, c.creep_deg_per_cycle),
        );
        let _ = look_at[2];
        let camera = match c.roll_deg {
            Some(range) => {
                let roll = uniform(
                    &mut Rng::new(self.seed, &format!("{}/{index}/roll", self.name)),
                    range,
                );
                camera.replacen("\n\n", &format!("\nroll_deg = {roll:.2}\n\n"), 1)
            }
            None => camera,
        };
        // The image's half width over the focal length (tan of the half field for a standard
        // lens, θd of it for a fisheye).
        let (camera, hfov, lens, half_width_over_f) = match c.fisheye {
            Some(f) => {
                let mut lens_rng = Rng::new(self.seed, &format!("{}/{index}/lens", self.name));
                if lens_rng.uniform() < f.share {
                    let hfov = uniform(&mut lens_rng, f.hfov_deg);
                    let (k1, k2) = (uniform(&mut lens_rng, f.k1), uniform(&mut lens_rng, f.k2));
                    let camera = camera
                        .lines()
                        .map(|l| {
                            if l.starts_with("hfov_deg = ") {
                                format!("lens = \"fisheye\"\nhfov_deg = {hfov:.3}")
                            } else if l.starts_with("distortion = ") {
                                format!("distortion = [{k1:.5}, {k2:.5}, 0.0, 0.0]")
                            } else {
                                l.to_owned()
                            }
                        })
                        .map(|l| l + "\n")
                        .collect::<String>();
                    let theta: f64 = (hfov / 2.0).to_radians();
                    (
                        camera,
                        hfov,
                        "fisheye ",
                        theta * (1.0 + k1 * theta.powi(2) + k2 * theta.powi(4)),
                    )
                } else {
                    (camera, hfov, "", (hfov / 2.0).to_radians().tan())
                }
            }
            None => (camera, hfov, "", (hfov / 2.0).to_radians().tan()),
        };
        let r = &self.render;
        let lamp_heading = rng.uniform() * std::f64::consts::TAU;
        let lamp = uniform(rng, r.lamp_offset_mm);
        let jpeg = if rng.uniform() < r.jpeg_share {
            int(rng, [r.jpeg_quality[0] as i32, r.jpeg_quality[1] as i32])
        } else {
            0
        };
        let render = format!(
            "[render]\ndefocus_sigma_px = {:.3}\nread_noise_dn = {:.2}\nexposure = {:.3}\nambient = {:.3}\n\
             lamp_offset_mm = [{:.1}, {:.1}, 0.0]\njpeg_quality = {jpeg}\n\n",
            uniform(rng, r.defocus_sigma_px),
            uniform(rng, r.read_noise_dn),
            uniform(rng, r.exposure),
            uniform(rng, r.ambient),
            lamp * lamp_heading.cos(),
            lamp * lamp_heading.sin(),
        );
        let f = &self.faults;
        let mut faults = String::new();
        let mut fault_names = Vec::new();
        let some_cycles = |rng: &mut Rng| {
            let first = 1 + (rng.uniform() * cycles as f64) as u32;
            format!("[{}, {}]", first.min(cycles), (first + 1).min(cycles))
        };
        if rng.uniform() < f.cable_share {
            let claw = 1 + (rng.uniform() * 4.0) as u32;
            faults += &format!(
                "[[faults]]\nkind = \"cable\"\nclaws = [{}]\ncycles = {}\n\n",
                claw.min(4),
                some_cycles(rng)
            );
            fault_names.push("cable");
        }
        if rng.uniform() < f.marker_shift_share {
            let claw = (1 + (rng.uniform() * 4.0) as u32).min(4);
            let offset = [signed(rng, [4.0, 9.0]), signed(rng, [4.0, 9.0])];
            faults += &format!(
                "[[faults]]\nkind = \"marker_shift\"\nclaw = {claw}\noffset_mm = [{:.2}, {:.2}]\ncycles = {}\n\n",
                offset[0],
                offset[1],
                some_cycles(rng)
            );
            fault_names.push("marker_shift");
        }
        if rng.uniform() < f.camera_pan_share && cycles > 1 {
            let before = 2 + (rng.uniform() * (cycles - 1) as f64) as u32;
            faults += &format!(
                "[[faults]]\nkind = \"camera_pan\"\nbefore_cycle = {}\npan_deg = {:.3}\ntilt_deg = {:.3}\n\n",
                before.min(cycles),
                signed(rng, f.camera_pan_deg),
                signed(rng, f.camera_pan_deg)
            );
            fault_names.push("camera_pan");
        }
        let name = format!("{}-{index:04}", self.name);
        // The sheet last, from a stream of its own (a family without maps draws as before).
        let mut sheet_rng = Rng::new(self.seed, &format!("{}/{index}/sheet", self.name));
        let (sheet, plugged, stays) = if sheet_rng.uniform() < self.sheet.map_share {
            let share = uniform(&mut sheet_rng, self.sheet.plugged_share);
            let claws_tubes: std::collections::HashSet<_> = sim
                .session
                .frames
                .iter()
                .flat_map(|f| f.claws.iter().map(|c| c.tube))
                .collect();
            let file = format!("{name}.tubes.csv");
            // The stays from a stream of their own (a family without them draws as before).
            let mut stay_rng = Rng::new(self.seed, &format!("{}/{index}/stays", self.name));
            let stays = uniform(&mut stay_rng, self.sheet.stay_cells)
                .round()
                .max(0.0) as usize;
            let lattice = site
                .as_ref()
                .map_or_else(sgloc_geometry::tubesheet::hualong_one, |s| {
                    s.lattice.clone()
                });
            let (plugged, stays) = write_tube_map(
                &dir.join(&file),
                &lattice,
                share,
                stays,
                &claws_tubes,
                &mut sheet_rng,
                &mut stay_rng,
            )?;
            (format!("[sheet]\nmap = \"{file}\"\n\n"), plugged, stays)
        } else {
            (String::new(), 0, 0)
        };
        // The sheet's face, from a stream of its own too.
        let mut surface_rng = Rng::new(self.seed, &format!("{}/{index}/surface", self.name));
        let (surface, surface_summary) = if surface_rng.uniform() < self.surface.share {
            let r = &self.surface;
            let (crown, stains, droplets) = (
                uniform(&mut surface_rng, r.weld_crown_mm),
                uniform(&mut surface_rng, r.stain_contrast),
                uniform(&mut surface_rng, r.droplets_per_m2),
            );
            let (gloss, plug_albedo, plug_gloss) = (
                uniform(&mut surface_rng, r.gloss),
                uniform(&mut surface_rng, r.plug_albedo),
                uniform(&mut surface_rng, r.plug_gloss),
            );
            let seed = surface_rng.next_u64() % 1_000_000;
            // Drawn after the rest (a family without it draws its sheets as before).
            let proud = uniform(&mut surface_rng, r.plug_proud_mm);
            let (proud_line, proud_text) = if proud > 0.0 {
                (
                    format!("plug_proud_mm = {proud:.2}\n"),
                    format!(", {proud:.1} mm proud"),
                )
            } else {
                Default::default()
            };
            (
                format!(
                    "[sheet.surface]\nweld_crown_mm = {crown:.2}\nstain_contrast = {stains:.3}\ndroplets_per_m2 = {droplets:.0}\ngloss = {gloss:.3}\nplug_albedo = {plug_albedo:.3}\nplug_gloss = {plug_gloss:.3}\n{proud_line}seed = {seed}\n\n",
                ),
                format!(", sheet surface: crowns {crown:.1} mm, stains {stains:.2}, {droplets:.0} droplets/m2, gloss {gloss:.2}, plugs {plug_albedo:.2}/{plug_gloss:.2}{proud_text}"),
            )
        } else {
            (String::new(), String::new())
        };
        let seed = self
            .seed
            .wrapping_mul(1_000_003)
            .wrapping_add(u64::from(index));
        // A narrow lens sees the calibration board from farther away, a lens wider than 95
        // degrees from closer (its squares in the image's corners too small otherwise): as far
        // as it fills the image as much as at the default lens's 450-750 mm (a lens of 70-95
        // degrees takes the default).
        // 25 views: the operator guidance's most, which pins a wide lens down better than 15.
        let calibration = if !(70.0..=95.0).contains(&hfov) {
            let farther = (89.0f64 / 2.0).to_radians().tan() / half_width_over_f;
            format!(
                "[calibration]\nviews = 25\ndistance_mm = [{:.0}, {:.0}]\n\n",
                450.0 * farther,
                750.0 * farther
            )
        } else {
            "[calibration]\nviews = 25\n\n".to_owned()
        };
        let text = format!("name = \"{name}\"\nseed = {seed}\n\n{camera}{render}{sheet}{surface}{calibration}{install}{gait}{path}{faults}{site_text}");
        // Parsed as the file it will be (a tube map is found beside it).
        let origin = dir.join(format!("{name}.toml"));
        let sim = match sgloc_sim::Simulator::new(&text, &origin.display().to_string()) {
            Ok(sim) => sim,
            Err(e) => return Ok(Err(format!("scene: {e:#}"))),
        };
        let install = sim.truth(0)?;
        if install.markers.iter().filter(|m| m.visible).count() < 4 {
            return Ok(Err(
                "the camera does not see all four markers at install".into()
            ));
        }
        let side = |m: &sgloc_sim::truth::MarkerTruth| {
            (0..4)
                .map(|k| {
                    let (a, b) = (m.corners_px[k], m.corners_px[(k + 1) % 4]);
                    (a[0] - b[0]).hypot(a[1] - b[1])
                })
                .fold(f64::MAX, f64::min)
        };
        let smallest = install.markers.iter().map(side).fold(f64::MAX, f64::min);
        let summary = format!(
            "{}{width}x{height}, {lens}hfov {hfov:.0} deg, camera {off:.0} mm off the path and {:.0} mm below, markers {smallest:.0} px, \
             {cycles} cycles, install claw 3 at [{row}, {col}], jpeg {jpeg}, {plugged} tubes plugged{}, faults [{}]{surface_summary}",
            layout.map_or(String::new(), |l| format!("{}: ", l.name)),
            -position[2],
            if stays > 0 { format!(", {stays} stay cells") } else { String::new() },
            fault_names.join(", ")
        );
        Ok(Ok((text, smallest, summary)))
    }
}

/// Writes the whole sheet of `lattice` as a tube map (`row,col,x_mm,y_mm,status`) into
/// `path`, about `share` of its tubes plugged and `stays` cells left out (a stay there, no
/// tube), none of `keep` (the claws' tubes); how many of each.
fn write_tube_map(
    path: &Path,
    lattice: &sgloc_geometry::tubesheet::Lattice,
    share: f64,
    stays: usize,
    keep: &std::collections::HashSet<sgloc_geometry::tubesheet::TubeId>,
    rng: &mut Rng,
    stay_rng: &mut Rng,
) -> Result<(usize, usize)> {
    use std::fmt::Write as _;
    let tubes = lattice.tubes();
    let plugs: Vec<bool> = tubes
        .iter()
        .map(|t| rng.uniform() < share && !keep.contains(&t.id))
        .collect();
    let mut free: Vec<usize> = (0..tubes.len())
        .filter(|&i| !plugs[i] && !keep.contains(&tubes[i].id))
        .collect();
    let mut stay = vec![false; tubes.len()];
    for _ in 0..stays.min(free.len()) {
        let k = ((stay_rng.uniform() * free.len() as f64) as usize).min(free.len() - 1);
        stay[free.swap_remove(k)] = true;
    }
    let mut text = String::from("# A drawn tube map: the sheet's lattice with plugged tubes; the cells of stays are not listed.\nrow,col,x_mm,y_mm,status\n");
    for (i, tube) in tubes.iter().enumerate().filter(|&(i, _)| !stay[i]) {
        let status = if plugs[i] { "plugged" } else { "ok" };
        writeln!(
            text,
            "{},{},{:.4},{:.4},{status}",
            tube.id.row, tube.id.col, tube.centre_mm.x, tube.centre_mm.y
        )?;
    }
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
    Ok((
        plugs.iter().filter(|p| **p).count(),
        stay.iter().filter(|s| **s).count(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    const FAMILY: &str = include_str!("../scenarios/family.toml");

    /// The committed family draws scenes the simulator takes, the same for the same seed and
    /// index, with the camera seeing the robot at install.
    #[test]
    fn the_family_draws_the_same_valid_scenes_from_its_seed() {
        let dir = std::env::temp_dir().join(format!("sgloc-family-{}", std::process::id()));
        let path = dir.join("family.toml");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(&path, FAMILY).unwrap();
        let family = Family::load(&path).unwrap();
        for k in 0..4 {
            let (a, b) = (
                family.draw(k, &dir.join("a")).unwrap(),
                family.draw(k, &dir.join("b")).unwrap(),
            );
            let text = std::fs::read_to_string(&a.path).unwrap();
            assert_eq!(
                text,
                std::fs::read_to_string(&b.path).unwrap(),
                "scene {k} drawn twice differs"
            );
            let sim = sgloc_sim::Simulator::load(&a.path).unwrap();
            assert!(
                sim.truth(0).unwrap().markers.iter().all(|m| m.visible),
                "scene {k}: {}",
                a.summary
            );
            assert!(a.smallest_marker_px > 8.0, "scene {k}: {}", a.summary);
        }
        assert_ne!(
            std::fs::read_to_string(family.draw(0, &dir.join("c")).unwrap().path).unwrap(),
            std::fs::read_to_string(family.draw(1, &dir.join("c")).unwrap().path).unwrap()
        );
    }

    /// The envelope family turns each camera about its axis (any angle) and the scenes take it;
    /// a family without `roll_deg` draws its scenes as before (the roll has its own stream):
    /// the committed family's scene 0 written with the range added differs only by its roll.
    #[test]
    fn the_envelope_family_rolls_the_camera_and_others_draw_as_before() {
        let dir = std::env::temp_dir().join(format!("sgloc-family-roll-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("envelope.toml");
        std::fs::write(&path, include_str!("../scenarios/envelope.toml")).unwrap();
        let envelope = Family::load(&path).unwrap();
        let mut rolls = Vec::new();
        for k in 0..4 {
            let scene = envelope.draw(k, &dir.join("e")).unwrap();
            let text = std::fs::read_to_string(&scene.path).unwrap();
            let file = sgloc_sim::scenario::Scenario::load(&scene.path).unwrap();
            assert!(text.contains("roll_deg = "), "scene {k}");
            rolls.push(file.camera.roll_deg);
            assert!(
                sgloc_sim::Simulator::load(&scene.path)
                    .unwrap()
                    .truth(0)
                    .unwrap()
                    .markers
                    .iter()
                    .all(|m| m.visible),
                "scene {k}"
            );
        }
        assert!(
            rolls.iter().all(|r| (0.0..=360.0).contains(r))
                && rolls.windows(2).any(|w| (w[0] - w[1]).abs() > 20.0),
            "{rolls:?}"
        );
        let plain = dir.join("family.toml");
        std::fs::write(&plain, FAMILY).unwrap();
        let rolled = dir.join("family-rolled.toml");
        std::fs::write(
            &rolled,
            FAMILY.replace(
                "repeatability_deg = [0.0, 0.08]",
                "repeatability_deg = [0.0, 0.08]\nroll_deg = [10.0, 20.0]",
            ),
        )
        .unwrap();
        let a = std::fs::read_to_string(
            Family::load(&plain)
                .unwrap()
                .draw(0, &dir.join("p"))
                .unwrap()
                .path,
        )
        .unwrap();
        let b = std::fs::read_to_string(
            Family::load(&rolled)
                .unwrap()
                .draw(0, &dir.join("r"))
                .unwrap()
                .path,
        )
        .unwrap();
        let without_roll: String = b
            .lines()
            .filter(|l| !l.starts_with("roll_deg"))
            .map(|l| format!("{l}\n"))
            .collect();
        assert_eq!(without_roll.trim_end(), a.trim_end());
        assert_ne!(a, b);
    }

    /// The envelope family mounts fisheye lenses on about its share of scenes (the simulator
    /// takes them), drawn from a stream of their own: without them the same scenes are drawn,
    /// their lens aside (its field, coefficients and the calibration distance it sets).
    #[test]
    fn the_envelope_family_mounts_fisheyes_and_the_rest_of_a_scene_is_as_drawn_without() {
        let dir = std::env::temp_dir().join(format!("sgloc-family-fisheye-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = include_str!("../scenarios/envelope.toml");
        let with = dir.join("envelope.toml");
        std::fs::write(&with, text).unwrap();
        let without = dir.join("envelope-no-fisheye.toml");
        std::fs::write(
            &without,
            text.replace(
                "[camera.fisheye]\nshare = 0.25",
                "[camera.fisheye]\nshare = 0.0",
            ),
        )
        .unwrap();
        assert_ne!(std::fs::read_to_string(&without).unwrap(), text);
        let (with, without) = (
            Family::load(&with).unwrap(),
            Family::load(&without).unwrap(),
        );
        let (mut fisheyes, mut compared) = (0, 0);
        for k in 0..12 {
            let a = std::fs::read_to_string(with.draw(k, &dir.join("a")).unwrap().path).unwrap();
            let b = std::fs::read_to_string(without.draw(k, &dir.join("b")).unwrap().path).unwrap();
            assert!(!b.contains("fisheye"), "scene {k}");
            if !a.contains("lens = \"fisheye\"") {
                assert_eq!(a, b, "scene {k}");
                continue;
            }
            fisheyes += 1;
            // A draw the lens made impossible (a standard lens that folds, markers out of a
            // narrower field) is drawn again: then the scenes differ from that attempt on.
            let attempt = |t: &str| {
                t.split("drawn at attempt ")
                    .nth(1)
                    .and_then(|r| r.split(':').next())
                    .map(str::to_owned)
            };
            if attempt(&a) != attempt(&b) {
                continue;
            }
            compared += 1;
            let lens_lines = |l: &&str| {
                [
                    "#",
                    "lens = ",
                    "hfov_deg = ",
                    "distortion = ",
                    "[calibration]",
                    "distance_mm = ",
                ]
                .iter()
                .any(|p| l.starts_with(p))
                    || l.is_empty()
            };
            let (a, b): (Vec<&str>, Vec<&str>) = (
                a.lines().filter(|l| !lens_lines(l)).collect(),
                b.lines().filter(|l| !lens_lines(l)).collect(),
            );
            assert_eq!(a, b, "scene {k}: more than the lens differs");
        }
        assert!((1..=7).contains(&fisheyes) && compared >= 1, "{fisheyes} fisheyes in 12 scenes at a share of 0.25, {compared} drawn at the same attempt");
    }

    /// The sheet family draws what a real sheet shows on about the share asked, each knob in
    /// its range, and the scenes take it (the simulator validates it).
    #[test]
    fn the_sheet_family_draws_sheet_surfaces_in_their_ranges() {
        let dir = std::env::temp_dir().join(format!("sgloc-family-surface-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("sheet.toml");
        std::fs::write(&path, include_str!("../scenarios/sheet.toml")).unwrap();
        let family = Family::load(&path).unwrap();
        let mut with_surface = 0;
        for k in 0..8 {
            let scene = family.draw(k, &dir.join("scenes")).unwrap();
            let sim = sgloc_sim::Simulator::load(&scene.path).unwrap();
            let surface = &sim.scenario().sheet.surface;
            if *surface != sgloc_sim::scenario::SurfaceSpec::default() {
                with_surface += 1;
                assert!(
                    (0.5..=2.5).contains(&surface.weld_crown_mm),
                    "scene {k}: {}",
                    scene.summary
                );
                assert!(
                    (0.0..=600.0).contains(&surface.droplets_per_m2)
                        && (0.0..=1.0).contains(&surface.gloss),
                    "scene {k}"
                );
                assert!((0.0..=10.0).contains(&surface.plug_proud_mm), "scene {k}");
                assert!(
                    scene.summary.contains("sheet surface") && scene.summary.contains("mm proud"),
                    "{}",
                    scene.summary
                );
            }
        }
        assert!(
            (3..=8).contains(&with_surface),
            "{with_surface} of 8 scenes with a surface at share 0.75"
        );
        // A range the wrong way round is refused naming its field.
        let bad = include_str!("../scenarios/sheet.toml")
            .replace("gloss = [0.0, 1.0]", "gloss = [1.0, 0.0]");
        std::fs::write(&path, bad).unwrap();
        assert!(Family::load(&path)
            .unwrap_err()
            .to_string()
            .contains("surface.gloss"));
        // So is a negative number of stays.
        let bad = include_str!("../scenarios/sheet.toml")
            .replace("# stay_cells = [0, 24]", "stay_cells = [-2, 3]");
        std::fs::write(&path, bad).unwrap();
        assert!(Family::load(&path)
            .unwrap_err()
            .to_string()
            .contains("sheet.stay_cells"));
    }

    /// A family whose sheets are all tube maps: each scene's map is written beside its file,
    /// plugs about the share asked and the stays' cells left out, none of the claws' tubes (the
    /// scene plans), and the pipeline is given it as its sheet.
    #[test]
    fn a_family_of_tube_maps_plugs_tubes_no_claw_stands_in() {
        let dir = std::env::temp_dir().join(format!("sgloc-family-maps-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("family.toml");
        let text = FAMILY
            .replace("map_share = 0.5", "map_share = 1.0")
            .replace(
                "plugged_share = [0.0, 0.03]",
                "plugged_share = [0.05, 0.05]\nstay_cells = [400, 400]",
            );
        std::fs::write(&path, text).unwrap();
        let family = Family::load(&path).unwrap();
        let scene = family.draw(2, &dir.join("scenes")).unwrap();
        let sim = sgloc_sim::Simulator::load(&scene.path).unwrap();
        let map = sim.scenario().sheet.map_tubes.clone().expect("a tube map");
        let share = map.plugged.len() as f64
            / sgloc_geometry::tubesheet::hualong_one().tubes().len() as f64;
        assert!(
            (0.04..0.06).contains(&share),
            "{} plugged ({share:.3})",
            map.plugged.len()
        );
        // Stays: cells left out of the map, drawn as plain sheet; none a claw's, and no guide
        // aimed at one.
        assert_eq!(
            map.not_drilled.len(),
            400,
            "the drawn map leaves out its stays' cells"
        );
        let plugged: std::collections::HashSet<_> = map.plugged.iter().copied().collect();
        let stays: std::collections::HashSet<_> = map.not_drilled.iter().copied().collect();
        for f in &sim.session.frames {
            assert!(
                f.claws
                    .iter()
                    .all(|c| !plugged.contains(&c.tube) && !stays.contains(&c.tube)),
                "frame {}",
                f.index
            );
            // Each guide on the axis of the tube it faces (not a stay's cell beside it).
            let guides = sim
                .session
                .world
                .robot
                .arm
                .guides(f.arm_joints_rad)
                .map(|g| f.body.to_world(&g));
            for (g, t) in guides.iter().zip(&f.guide_tubes) {
                let off = (g - sim.session.world.sheet.true_centre(*t)).norm();
                assert!(
                    off < 0.5,
                    "frame {}: a guide {off:.1} mm off tube {t}",
                    f.index
                );
            }
        }
        assert!(
            scene.summary.contains(&format!(
                "{} tubes plugged, 400 stay cells",
                map.plugged.len()
            )),
            "{}",
            scene.summary
        );
        let camera = dir.join("camera.yml");
        std::fs::write(&camera, "").unwrap();
        let config = crate::harness::Variant::of(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/pipeline.toml"
        )))
        .unwrap()
        .session(&scene.path, &camera)
        .unwrap()
        .write(&dir, "mapped")
        .unwrap();
        let written = std::fs::read_to_string(config).unwrap();
        assert!(written.contains("family-0002.tubes.csv"), "{written}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_bad_family_names_its_field() {
        let dir = std::env::temp_dir().join(format!("sgloc-family-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (from, to, field) in [
            ("jpeg_share = 0.33", "jpeg_share = 1.5", "render.jpeg_share"),
            ("k1 = [-0.20, 0.02]", "k1 = [0.02, -0.20]", "camera.k1"),
            ("legs = [1, 3]", "legs = [1, 3]\nsteps = 2", "path"),
        ] {
            let path = dir.join("bad.toml");
            std::fs::write(&path, FAMILY.replace(from, to)).unwrap();
            let e = format!("{:#}", Family::load(&path).unwrap_err());
            assert!(e.contains("bad.toml") && e.contains(field), "{e}");
        }
    }

    /// A family over three steam generators: scene k on layout k mod 3, each drawn on its own
    /// sheet (lattice, pitch) with its own robot, the claws installed in its robot's pattern
    /// (the planner refuses a scene whose claws leave it), the site written into the scene for
    /// the pipeline; a layout whose site file is missing is refused naming the field.
    #[test]
    fn a_family_of_layouts_draws_each_sheet_with_its_own_robot() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/layouts.toml");
        let family = Family::load(&path).unwrap();
        assert_eq!(family.layouts.len(), 3);
        let dir = std::env::temp_dir().join(format!("sgloc-family-layouts-{}", std::process::id()));
        for k in 0..3u32 {
            let scene = family.draw(k, &dir).unwrap();
            let layout = &family.layouts[k as usize];
            assert_eq!(scene.layout, layout.name);
            assert!(
                scene.summary.starts_with(&format!("{}: ", layout.name)),
                "{}",
                scene.summary
            );
            let sim = sgloc_sim::Simulator::load(&scene.path).unwrap();
            let site = layout.read(&family.dir).unwrap();
            let drawn = &sim.scenario().site_drawing;
            assert_eq!(
                (drawn.lattice.kind, drawn.lattice.pitch_mm),
                (site.lattice.kind, site.lattice.pitch_mm),
                "{}",
                layout.name
            );
            assert_eq!(drawn.robot, site.robot, "{}", layout.name);
            let text = std::fs::read_to_string(&scene.path).unwrap();
            assert!(
                text.contains("[site") && text.contains("numbering"),
                "{text}"
            );
        }
        let bad = dir.join("bad.toml");
        let sites = Path::new(env!("CARGO_MANIFEST_DIR")).join("sites");
        let text = std::fs::read_to_string(&path)
            .unwrap()
            .replace("../sites/square.toml", "nowhere.toml")
            .replace("\"../sites/", &format!("\"{}/", sites.display()));
        std::fs::write(&bad, text).unwrap();
        let e = format!("{:#}", Family::load(&bad).unwrap_err());
        assert!(
            e.contains("layouts[1].site") && e.contains("nowhere.toml"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
