//! The scenario file (TOML): the tube sheet, the camera and its moves, the robot as built, the
//! install position, the crawl path, the renderer's settings and the faults to inject.
//!
//! Every field has a default (the paper's experiment, `scenarios/paper.toml`), so a scenario
//! names only what it changes. Unknown fields are errors naming the file and the field.

use anyhow::{anyhow, bail, Result};
use serde::Deserialize;
use sgloc_geometry::robot::RobotModel;
use sgloc_geometry::site::{SheetSource, SiteSpec};
use sgloc_geometry::tubesheet::Lattice;
use std::path::Path;

/// A whole scenario.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// Short name, written into the dataset and the summaries.
    pub name: String,
    /// Seeds every random draw: tolerances, noise, the pan/tilt head's error.
    pub seed: u64,
    pub camera: CameraSpec,
    pub sheet: SheetSpec,
    pub robot: RobotBuild,
    pub install: Install,
    pub gait: Gait,
    /// The crawl path: each entry is `cycles` crawl cycles moving the robot by the same step.
    pub path: Vec<PathLeg>,
    pub render: RenderSpec,
    pub faults: Vec<Fault>,
    pub calibration: CalibrationSpec,
    /// The robot, the sheet and the plant's numbering, as a pipeline's `[site]` declares them
    /// (`sgloc_geometry::site`): the sheet is drilled on its lattice and the robot built to its
    /// drawing. Paths are relative to the scenario file.
    pub site: SiteSpec,
    /// What `site` says, read when the scenario is.
    #[serde(skip)]
    pub site_drawing: SiteDrawing,
}

/// The lattice the sheet is drilled on and the robot's drawing, from the scenario's `[site]`.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteDrawing {
    pub lattice: Lattice,
    pub robot: RobotModel,
}

impl Default for SiteDrawing {
    fn default() -> Self {
        Self {
            lattice: sgloc_geometry::tubesheet::hualong_one(),
            robot: RobotModel::paper_default(),
        }
    }
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            name: "paper".into(),
            seed: 2026,
            camera: CameraSpec::default(),
            sheet: SheetSpec::default(),
            robot: RobotBuild::default(),
            install: Install::default(),
            gait: Gait::default(),
            path: paper_path(),
            render: RenderSpec::default(),
            faults: Vec::new(),
            calibration: CalibrationSpec::default(),
            site: SiteSpec::default(),
            site_drawing: SiteDrawing::default(),
        }
    }
}

/// The true camera. The pipeline never sees these values: it calibrates its intrinsics from the
/// rendered chessboard views and solves its extrinsics from the markers.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    pub width_px: u32,
    pub height_px: u32,
    /// The lens's projection: `standard` (a rectilinear lens with OpenCV's polynomial
    /// distortion) or `fisheye` (`cv::fisheye`'s: the image radius grows with the ray's angle,
    /// as in the wide lenses of 100 degrees and more).
    pub lens: Lens,
    /// Horizontal field of view. Standard lens: of the undistorted pinhole, fx = (width/2) /
    /// tan(hfov/2). Fisheye: across the image's centre row, fx = (width/2) / θd(hfov/2).
    pub hfov_deg: f64,
    /// Principal point offset from the image centre, px (a real lens is never centred).
    pub principal_offset_px: [f64; 2],
    /// OpenCV coefficients: standard lens k1, k2, p1, p2, k3 (and k4 k5 k6 for a rational
    /// lens, s1..s4 for thin prism: 5, 8 or 12 values); fisheye k1..k4.
    pub distortion: Vec<f64>,
    /// Camera centre in tube-sheet coordinates, mm (z < 0: below the sheet).
    pub position_mm: [f64; 3],
    /// The point on the sheet the optical axis meets at pan = tilt = 0.
    pub look_at_mm: [f64; 3],
    /// The camera turned about its optical axis, degrees (0: the image's rows along the sheet's
    /// x axis as far as the axis allows): a camera on a mast is mounted at any angle.
    pub roll_deg: f64,
    /// Standard deviation of where the pan/tilt head stops against where it was sent, per axis.
    pub pan_tilt_repeatability_deg: f64,
    /// How far the head creeps per crawl cycle, (pan, tilt): the robot's vibration through the
    /// chamber walks an unlocked head slowly off, which is why the paper's error grows with
    /// position when the extrinsics are not updated.
    pub pan_tilt_creep_deg_per_cycle: [f64; 2],
}

impl Default for CameraSpec {
    fn default() -> Self {
        Self {
            width_px: 2560,
            height_px: 1440,
            hfov_deg: 89.0,
            principal_offset_px: [3.2, -2.1],
            lens: Lens::Standard,
            distortion: vec![-0.08, 0.015, 0.0003, -0.0002, 0.0],
            position_mm: [1400.0, 800.0, -1450.0],
            look_at_mm: [1400.0, 800.0, 0.0],
            roll_deg: 0.0,
            pan_tilt_repeatability_deg: 0.05,
            pan_tilt_creep_deg_per_cycle: [0.005, 0.008],
        }
    }
}

/// The simulated lens's projection.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Lens {
    #[default]
    Standard,
    Fisheye,
}

impl CameraSpec {
    /// The lens's distortion, checked against its model.
    pub fn distortion_model(&self) -> Result<sgloc_geometry::Distortion> {
        let model = match self.lens {
            Lens::Standard => sgloc_geometry::Distortion::from_slice(&self.distortion),
            Lens::Fisheye => sgloc_geometry::Distortion::for_model(
                sgloc_geometry::LensModel::Fisheye,
                &self.distortion,
            ),
        };
        model.map_err(|e| anyhow!("field `camera.distortion`: {e}"))
    }

    pub fn fx_px(&self) -> f64 {
        let half = (self.hfov_deg.to_radians() / 2.0).tan();
        let half = match self.distortion_model() {
            Ok(d @ sgloc_geometry::Distortion::Fisheye(_)) => d.radial(half),
            _ => half,
        };
        self.width_px as f64 / 2.0 / half
    }
}

/// The tube sheet as drilled.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SheetSpec {
    /// `hualong_one`, the one value: the sheet's lattice is `[site] sheet`'s (Hualong One's
    /// by default).
    pub layout: String,
    /// Drilling tolerance: each true tube centre is off its nominal place by this (per axis).
    pub tube_position_sigma_mm: f64,
    pub tube_outer_diameter_mm: f64,
    pub tube_inner_diameter_mm: f64,
    /// Inner radius of the channel head (the hemispherical water chamber) at the sheet; by
    /// default 150 mm beyond the tube field's outline (1700 mm on Hualong One's).
    pub shell_radius_mm: Option<f64>,
    pub divider_thickness_mm: f64,
    /// A tube map (CSV `row,col,x_mm,y_mm,status`, the file `[site] sheet` reads), relative to
    /// the scenario file: every tube it lists must be one of the lattice's at its place; its
    /// `plugged` and `unusable` tubes are drawn plugged, its `sleeved` ones open, its
    /// `tie_rod` and `no_tube` cells and the lattice's cells it does not list are not drilled
    /// (plain sheet), and no claw may stand in any but a tube in service, as the pipeline
    /// reads it. (Or give it as `[site] sheet = { lattice = ..., map = ... }`.)
    pub map: Option<String>,
    /// What `map` says, read when the scenario is: its plugged tubes and the layout's tubes it
    /// does not list, each sorted.
    #[serde(skip)]
    pub map_tubes: Option<SheetMapTubes>,
    /// How the sheet's face looks beyond its drilling (none of it by default: clean, matte).
    pub surface: SurfaceSpec,
}

/// What a real tube sheet shows besides its tubes (`[sheet.surface]`): the weld crowns around
/// the tube ends, deposits and stains on the cladding, water droplets, the wet metal's glint
/// of the lamp, and plugs that shine. Each is off at its default.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SurfaceSpec {
    /// The weld crown's width beyond each tube's outer radius, mm (0: none; the ligament
    /// between two tubes of a 25 mm pitch is 7.5 mm).
    pub weld_crown_mm: f64,
    pub weld_crown_albedo: f32,
    /// Deposits and stains: the cladding's albedo varies by up to this share either way, in
    /// patches of about `stain_scale_mm` (0: even).
    pub stain_contrast: f64,
    pub stain_scale_mm: f64,
    /// Water droplets on the cladding, per square metre, and their radius range, mm.
    pub droplets_per_m2: f64,
    pub droplet_radius_mm: [f64; 2],
    /// A droplet's glint (the share of the lamp's light it mirrors).
    pub droplet_gloss: f32,
    /// The wet cladding's and tube ends' glint (0: matte).
    pub gloss: f32,
    /// A plug's albedo and glint: a plug standing proud of the sheet is bright machined metal.
    pub plug_albedo: f32,
    pub plug_gloss: f32,
    /// How far a plug's head stands out of the sheet, mm (0: flush): seen off its axis, the
    /// head moves off the bore's centre and its side shows.
    pub plug_proud_mm: f64,
    /// Seeds the stains and droplets.
    pub seed: u64,
}

impl Default for SurfaceSpec {
    fn default() -> Self {
        Self {
            weld_crown_mm: 0.0,
            weld_crown_albedo: 0.45,
            stain_contrast: 0.0,
            stain_scale_mm: 80.0,
            droplets_per_m2: 0.0,
            droplet_radius_mm: [1.0, 3.0],
            droplet_gloss: 0.6,
            gloss: 0.0,
            plug_albedo: crate::scene::albedo::PLUG,
            plug_gloss: 0.0,
            plug_proud_mm: 0.0,
            seed: 0,
        }
    }
}

/// Droplets are drawn one at most per cell of this side, mm, clear of the cell's edges.
const DROPLET_CELL_MM: f64 = 20.0;

impl SurfaceSpec {
    /// A number that changes with anything that changes how the surface looks.
    pub fn key(&self) -> u64 {
        // A flush plug keeps the key a sheet had before plugs could stand proud.
        let proud = (self.plug_proud_mm > 0.0).then(|| self.plug_proud_mm.to_bits());
        let fields = [
            self.weld_crown_mm.to_bits(),
            u64::from(self.weld_crown_albedo.to_bits()),
            self.stain_contrast.to_bits(),
            self.stain_scale_mm.to_bits(),
            self.droplets_per_m2.to_bits(),
            self.droplet_radius_mm[0].to_bits(),
            self.droplet_radius_mm[1].to_bits(),
            u64::from(self.droplet_gloss.to_bits()),
            u64::from(self.gloss.to_bits()),
            u64::from(self.plug_albedo.to_bits()),
            u64::from(self.plug_gloss.to_bits()),
            self.seed,
        ];
        crate::rng::hash(&fields.into_iter().chain(proud).collect::<Vec<u64>>())
    }

    /// The cladding's albedo at `p` over its clean albedo: smooth value noise (bilinear over a
    /// hashed grid of `stain_scale_mm`, smoothstepped), 1 when there are no stains.
    pub fn stain(&self, p: &nalgebra::Point2<f64>) -> f64 {
        if self.stain_contrast <= 0.0 {
            return 1.0;
        }
        let (x, y) = (p.x / self.stain_scale_mm, p.y / self.stain_scale_mm);
        let (i, j) = (x.floor(), y.floor());
        let (fx, fy) = (x - i, y - j);
        let smooth = |t: f64| t * t * (3.0 - 2.0 * t);
        let (sx, sy) = (smooth(fx), smooth(fy));
        let at = |di: f64, dj: f64| {
            2.0 * crate::rng::unit(crate::rng::hash(&[
                self.seed,
                0x57A1,
                (i + di) as i64 as u64,
                (j + dj) as i64 as u64,
            ])) - 1.0
        };
        let top = at(0.0, 0.0) * (1.0 - sx) + at(1.0, 0.0) * sx;
        let bottom = at(0.0, 1.0) * (1.0 - sx) + at(1.0, 1.0) * sx;
        (1.0 + self.stain_contrast * (top * (1.0 - sy) + bottom * sy)).max(0.05)
    }

    /// The droplet at `p`, as a number telling droplets apart, when there is one.
    pub fn droplet_at(&self, p: &nalgebra::Point2<f64>) -> Option<u64> {
        if self.droplets_per_m2 <= 0.0 {
            return None;
        }
        let (i, j) = (
            (p.x / DROPLET_CELL_MM).floor(),
            (p.y / DROPLET_CELL_MM).floor(),
        );
        let key = crate::rng::hash(&[self.seed, 0xD209, i as i64 as u64, j as i64 as u64]);
        let chance = self.droplets_per_m2 * DROPLET_CELL_MM * DROPLET_CELL_MM / 1e6;
        if crate::rng::unit(key) >= chance {
            return None;
        }
        let [lo, hi] = self.droplet_radius_mm;
        let radius = lo + (hi - lo) * crate::rng::unit(crate::rng::mix(key ^ 1));
        let room = (DROPLET_CELL_MM - 2.0 * radius).max(0.0);
        let cx = i * DROPLET_CELL_MM + radius + room * crate::rng::unit(crate::rng::mix(key ^ 2));
        let cy = j * DROPLET_CELL_MM + radius + room * crate::rng::unit(crate::rng::mix(key ^ 3));
        ((p.x - cx).hypot(p.y - cy) < radius).then_some(key)
    }

    /// Every field in its range; errors name it.
    pub fn validate(&self) -> Result<()> {
        let field = |name: &str, ok: bool, want: &str| {
            if ok {
                Ok(())
            } else {
                Err(anyhow!("field `sheet.surface.{name}`: {want}"))
            }
        };
        field(
            "weld_crown_mm",
            (0.0..=3.5).contains(&self.weld_crown_mm),
            "must be within 0..=3.5 mm (the ligament between tubes)",
        )?;
        field(
            "stain_contrast",
            (0.0..=0.9).contains(&self.stain_contrast),
            "must be within 0..=0.9",
        )?;
        field("stain_scale_mm", self.stain_scale_mm > 0.0, "must be > 0")?;
        field(
            "droplets_per_m2",
            self.droplets_per_m2 >= 0.0 && self.droplets_per_m2 <= 2500.0,
            "must be within 0..=2500 (one a 20 mm cell)",
        )?;
        let [lo, hi] = self.droplet_radius_mm;
        field(
            "droplet_radius_mm",
            lo > 0.0 && lo <= hi && hi <= 8.0,
            "must be [lo, hi] with 0 < lo <= hi <= 8 mm",
        )?;
        field(
            "plug_proud_mm",
            (0.0..=20.0).contains(&self.plug_proud_mm),
            "must be within 0..=20 mm",
        )?;
        for (name, v) in [
            ("weld_crown_albedo", self.weld_crown_albedo),
            ("plug_albedo", self.plug_albedo),
        ] {
            field(name, (0.0..=1.0).contains(&v), "must be within 0..=1")?;
        }
        for (name, v) in [
            ("gloss", self.gloss),
            ("droplet_gloss", self.droplet_gloss),
            ("plug_gloss", self.plug_gloss),
        ] {
            field(name, (0.0..=5.0).contains(&v), "must be within 0..=5")?;
        }
        Ok(())
    }
}

/// The tubes a scenario's tube map takes off the lattice.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SheetMapTubes {
    pub plugged: Vec<sgloc_geometry::tubesheet::TubeId>,
    pub not_drilled: Vec<sgloc_geometry::tubesheet::TubeId>,
    /// Drilled and open, but no claw anchors there (sleeved tubes).
    pub no_claw: Vec<sgloc_geometry::tubesheet::TubeId>,
}

impl SheetMapTubes {
    /// Reads a tube map and checks it against the lattice it was drilled on; errors name the
    /// file, the line and the cell.
    pub fn load(path: &Path, lattice: &Lattice) -> Result<Self> {
        use sgloc_geometry::tubesheet::{TubeMap, TubeStatus};
        let map = TubeMap::load_on(path, lattice).map_err(|e| anyhow!("{e}"))?;
        let mut tubes = Self::default();
        for tube in map.tubes() {
            match tube.status {
                TubeStatus::InService => {}
                TubeStatus::Plugged | TubeStatus::Unusable => tubes.plugged.push(tube.id),
                TubeStatus::Sleeved => tubes.no_claw.push(tube.id),
                TubeStatus::TieRod | TubeStatus::NoTube => tubes.not_drilled.push(tube.id),
            }
        }
        tubes.not_drilled.extend(
            lattice
                .tubes()
                .into_iter()
                .map(|t| t.id)
                .filter(|id| map.get(*id).is_none()),
        );
        for list in [
            &mut tubes.plugged,
            &mut tubes.not_drilled,
            &mut tubes.no_claw,
        ] {
            list.sort_unstable_by_key(|t| (t.row, t.col));
        }
        Ok(tubes)
    }
}

impl Default for SheetSpec {
    fn default() -> Self {
        Self {
            layout: "hualong_one".into(),
            tube_position_sigma_mm: 0.03,
            tube_outer_diameter_mm: 17.48,
            tube_inner_diameter_mm: 15.46,
            shell_radius_mm: None,
            divider_thickness_mm: 50.0,
            map: None,
            map_tubes: None,
            surface: SurfaceSpec::default(),
        }
    }
}

/// How the real robot differs from its drawing (`sgloc_geometry::robot::RobotModel`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RobotBuild {
    /// OpenCV predefined dictionary the four markers (ids of the robot model, 0..3) come from.
    pub dictionary: String,
    /// Marker centre off the claw axis (machining and gluing), per axis.
    pub marker_position_sigma_mm: f64,
    /// Marker face depth off its nominal depth.
    pub marker_depth_sigma_mm: f64,
    /// Marker turned on its mount.
    pub marker_yaw_sigma_deg: f64,
    /// Marker face tilted from the sheet's plane, per axis.
    pub marker_tilt_sigma_deg: f64,
    /// Leg and arm link lengths off their drawing.
    pub link_length_sigma_mm: f64,
    /// How far a released claw retracts out of its tube.
    pub retract_mm: f64,
}

impl Default for RobotBuild {
    fn default() -> Self {
        Self {
            dictionary: "DICT_4X4_50".into(),
            marker_position_sigma_mm: 0.2,
            marker_depth_sigma_mm: 0.3,
            marker_yaw_sigma_deg: 0.3,
            marker_tilt_sigma_deg: 0.2,
            link_length_sigma_mm: 0.05,
            retract_mm: 35.0,
        }
    }
}

/// The install position (`[install] tubes`): shared with the extrinsics stage, which reads it
/// from a scenario file without the simulator.
pub use sgloc_geometry::robot::Install;

/// Frames rendered per phase of a crawl cycle, and the simulated clock.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Gait {
    pub install_frames: u32,
    pub body_move_frames: u32,
    pub leg_release_frames: u32,
    pub leg_swing_frames: u32,
    pub leg_anchor_frames: u32,
    /// Frames once every claw is anchored again (the first is where the cycle completes).
    pub settled_frames: u32,
    /// Simulated time between two frames.
    pub frame_interval_ms: u64,
    /// The order the legs step in, by claw number.
    pub leg_order: Vec<u32>,
}

impl Default for Gait {
    fn default() -> Self {
        Self {
            install_frames: 2,
            body_move_frames: 1,
            leg_release_frames: 0,
            leg_swing_frames: 1,
            leg_anchor_frames: 0,
            settled_frames: 1,
            frame_interval_ms: 500,
            leg_order: vec![1, 4, 2, 3],
        }
    }
}

/// `cycles` crawl cycles, each moving all four claws by `rows` and `cols` tubes.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PathLeg {
    #[serde(default)]
    pub rows: i32,
    #[serde(default)]
    pub cols: i32,
    #[serde(default = "one")]
    pub cycles: u32,
}

fn one() -> u32 {
    1
}

/// The paper's 40 positions through Fig. 6 a–d: install three cycles before 6a; 6a after
/// cycle 3, 6b after cycle 10, 6c after cycle 19, 6d after cycle 23; then back up the sheet.
pub fn paper_path() -> Vec<PathLeg> {
    vec![
        PathLeg {
            rows: 0,
            cols: 4,
            cycles: 3,
        },
        PathLeg {
            rows: -2,
            cols: 0,
            cycles: 7,
        },
        PathLeg {
            rows: 0,
            cols: 4,
            cycles: 9,
        },
        PathLeg {
            rows: 0,
            cols: 4,
            cycles: 4,
        },
        PathLeg {
            rows: 2,
            cols: 0,
            cycles: 7,
        },
        PathLeg {
            rows: 0,
            cols: -4,
            cycles: 10,
        },
    ]
}

/// The image formation.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RenderSpec {
    /// Samples per axis in a pixel that straddles an edge (a flat pixel takes its corners).
    pub edge_samples: u32,
    /// The same where the edge belongs to a marker (its corners must be right to a small
    /// fraction of a pixel).
    pub marker_edge_samples: u32,
    /// Gaussian defocus of the whole image, px.
    pub defocus_sigma_px: f64,
    /// Read noise, standard deviation in grey levels.
    pub read_noise_dn: f64,
    /// Shot noise: variance per grey level of signal.
    pub shot_noise_gain: f64,
    /// Exposure: grey level of a white surface at 1.5 m lit head-on, over 255.
    pub exposure: f64,
    /// Diffuse light from the chamber walls, relative to the lamp at 1.5 m.
    pub ambient: f64,
    /// Lamp position relative to the camera centre (tube-sheet axes), mm.
    pub lamp_offset_mm: [f64; 3],
    /// Exponent on cos⁴ of the off-axis angle (0: no vignetting, 1: the natural law).
    pub vignetting: f64,
    /// 0: lossless frames; 1..=100: frames pass through JPEG at this quality.
    pub jpeg_quality: u32,
    /// Noise and blur off: the exact ray-cast image (for tests of the geometry).
    pub ideal: bool,
}

impl Default for RenderSpec {
    fn default() -> Self {
        Self {
            edge_samples: 4,
            marker_edge_samples: 8,
            defocus_sigma_px: 0.35,
            read_noise_dn: 2.0,
            shot_noise_gain: 0.05,
            exposure: 1.2,
            ambient: 0.25,
            lamp_offset_mm: [120.0, 0.0, 0.0],
            vignetting: 0.5,
            jpeg_quality: 0,
            ideal: false,
        }
    }
}

/// The chessboard views rendered for the pipeline's intrinsic calibration.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationSpec {
    pub views: u32,
    /// Inner corners, columns x rows.
    pub inner_corners: [u32; 2],
    pub square_mm: f64,
    /// Board distance from the camera, mm (nearest, farthest).
    pub distance_mm: [f64; 2],
}

impl Default for CalibrationSpec {
    fn default() -> Self {
        Self {
            views: 15,
            inner_corners: [9, 6],
            square_mm: 25.0,
            distance_mm: [450.0, 750.0],
        }
    }
}

/// Something going wrong on purpose.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Fault {
    /// A hose loop sags between the camera and each listed claw's marker during the cycles.
    Cable { claws: Vec<u32>, cycles: Vec<u32> },
    /// A marker plate knocked on its mount: its marker sits `offset_mm` off the claw axis during
    /// the cycles, so its claw appears that far away. The offset is in the axes of the leg's last
    /// link (x along the link, as the sheet's x when the link points that way): the plate stays
    /// on its mount and turns with the link.
    MarkerShift {
        claw: u32,
        offset_mm: [f64; 2],
        cycles: Vec<u32>,
    },
    /// The pan/tilt head is sent by (pan, tilt) while the robot stands, just before the cycle.
    /// It stops within `camera.pan_tilt_repeatability_deg` of where it was sent.
    CameraPan {
        before_cycle: u32,
        pan_deg: f64,
        tilt_deg: f64,
    },
}

impl Fault {
    /// Whether a cable covers `claw` during `cycle`.
    pub fn cable_over(&self, claw: u32, cycle: u32) -> bool {
        matches!(self, Fault::Cable { claws, cycles } if claws.contains(&claw) && cycles.contains(&cycle))
    }
}

impl Scenario {
    /// Parses a scenario; errors name the file and the field. `origin` is the file it came
    /// from: a tube map is found relative to it.
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let de = toml::Deserializer::parse(text).map_err(|e| anyhow!("{origin}: {e}"))?;
        let mut scenario: Scenario = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            anyhow!("{origin}: field `{path}`: {}", e.into_inner().message())
        })?;
        scenario
            .read_site(origin)
            .map_err(|e| anyhow!("{origin}: {e:#}"))?;
        scenario.validate().map_err(|e| anyhow!("{origin}: {e}"))?;
        Ok(scenario)
    }

    /// Reads the site's robot, lattice and tube map (relative to the scenario file `origin`).
    fn read_site(&mut self, origin: &str) -> Result<()> {
        let dir = Path::new(origin)
            .parent()
            .unwrap_or(Path::new(""))
            .to_path_buf();
        let resolve = SiteSpec::resolver(&dir);
        let robot = self
            .site
            .robot_from(&resolve)
            .map_err(|e| anyhow!("field `{}`: {}", e.field, e.message))?;
        let Some(lattice) = self.site.lattice() else {
            bail!("field `site.sheet`: the simulator drills the sheet on a lattice: give `sheet = {{ lattice = {{ ... }}, map = \"...\" }}` (a tube map alone has no lattice to draw)");
        };
        let site_map = match &self.site.sheet {
            SheetSource::Described(d) => d.map.as_deref(),
            SheetSource::Named(_) => None,
        };
        let map = match (site_map, self.sheet.map.as_deref()) {
            (Some(_), Some(_)) => bail!("field `sheet.map`: the site's sheet has its map already (`site.sheet.map`): give it once"),
            (Some(m), None) => Some(("site.sheet.map", resolve(m))),
            (None, Some(_)) => self.map_path(origin).map(|p| ("sheet.map", p)),
            (None, None) => None,
        };
        if let Some((field, path)) = map {
            self.sheet.map_tubes = Some(
                SheetMapTubes::load(&path, &lattice)
                    .map_err(|e| anyhow!("field `{field}`: {e}"))?,
            );
        }
        // The whole site as the pipeline would read it (its numbering too).
        self.site
            .load(&resolve)
            .map_err(|e| anyhow!("field `{}`: {}", e.field, e.message))?;
        self.site_drawing = SiteDrawing { lattice, robot };
        Ok(())
    }

    /// The tube map's file, relative to the scenario file `origin`.
    pub fn map_path(&self, origin: &str) -> Option<std::path::PathBuf> {
        let map = Path::new(self.sheet.map.as_ref()?);
        Some(match Path::new(origin).parent() {
            Some(dir) if map.is_relative() => dir.join(map),
            _ => map.to_path_buf(),
        })
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow!("cannot read scenario {}: {e}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Range checks beyond the types; each error names its field.
    pub fn validate(&self) -> Result<()> {
        let c = &self.camera;
        if !(64..=8192).contains(&c.width_px) || !(64..=8192).contains(&c.height_px) {
            bail!("field `camera.width_px`/`camera.height_px`: 64..=8192 px");
        }
        if !(10.0..=150.0).contains(&c.hfov_deg) {
            bail!("field `camera.hfov_deg`: 10..=150 degrees");
        }
        c.distortion_model()?;
        if !c
            .pan_tilt_creep_deg_per_cycle
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 1.0)
        {
            bail!(
                "field `camera.pan_tilt_creep_deg_per_cycle`: finite, at most 1 degree per cycle"
            );
        }
        if c.position_mm[2] >= -100.0 {
            bail!("field `camera.position_mm`: the camera must be below the sheet (z < -100 mm)");
        }
        if self.sheet.layout != "hualong_one" {
            bail!("field `sheet.layout`: `{}`: give another sheet as `[site] sheet` (a lattice, with its tube map)", self.sheet.layout);
        }
        let outline_mm = self
            .site_drawing
            .lattice
            .outline
            .map_or(0.0, |o| o.radius_mm);
        if self
            .sheet
            .shell_radius_mm
            .is_some_and(|r| !(r.is_finite() && r >= outline_mm + 50.0))
        {
            bail!("field `sheet.shell_radius_mm`: the channel head must hold the tube field (radius {outline_mm} mm) with 50 mm to spare");
        }
        if !(self.sheet.tube_inner_diameter_mm > 0.0
            && self.sheet.tube_inner_diameter_mm < self.sheet.tube_outer_diameter_mm)
        {
            bail!("field `sheet.tube_inner_diameter_mm`: must be > 0 and below the outer diameter");
        }
        self.sheet.surface.validate()?;
        if self.install.tubes.len() != 4 {
            bail!(
                "field `install.tubes`: give the tubes of claws 1, 2, 3 and 4 ({} given)",
                self.install.tubes.len()
            );
        }
        let r = &self.render;
        if !(1..=16).contains(&r.edge_samples) || !(1..=16).contains(&r.marker_edge_samples) {
            bail!("field `render.edge_samples`/`render.marker_edge_samples`: 1..=16");
        }
        if r.jpeg_quality > 100 {
            bail!("field `render.jpeg_quality`: 0 (off) or 1..=100");
        }
        for (name, v) in [
            ("render.defocus_sigma_px", r.defocus_sigma_px),
            ("render.read_noise_dn", r.read_noise_dn),
            ("render.shot_noise_gain", r.shot_noise_gain),
            ("render.exposure", r.exposure),
            ("render.ambient", r.ambient),
            ("render.vignetting", r.vignetting),
            ("robot.retract_mm", self.robot.retract_mm),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("field `{name}`: must be a finite number >= 0");
            }
        }
        let mut order = self.gait.leg_order.clone();
        order.sort_unstable();
        if order != [1, 2, 3, 4] {
            bail!(
                "field `gait.leg_order`: each of claws 1..4 exactly once ({:?})",
                self.gait.leg_order
            );
        }
        if self.gait.settled_frames == 0 {
            bail!("field `gait.settled_frames`: at least 1 (the frame where a cycle completes)");
        }
        if self.gait.install_frames == 0 {
            bail!("field `gait.install_frames`: at least 1");
        }
        for (i, f) in self.faults.iter().enumerate() {
            let claws: Vec<u32> = match f {
                Fault::Cable { claws, .. } => claws.clone(),
                Fault::MarkerShift { claw, .. } => vec![*claw],
                Fault::CameraPan { .. } => vec![],
            };
            if let Some(c) = claws.iter().find(|c| !(1..=4).contains(*c)) {
                bail!("field `faults[{i}]`: claw {c} is not one of 1..4");
            }
        }
        if self.calibration.views > 0 && self.calibration.views < 4 {
            bail!("field `calibration.views`: 0 or at least 4");
        }
        Ok(())
    }

    /// Number of crawl cycles after install.
    pub fn cycles(&self) -> u32 {
        self.path.iter().map(|p| p.cycles).sum()
    }

    /// The step of cycle `n` (1-based), in tubes (rows, cols).
    pub fn step(&self, cycle: u32) -> Option<(i32, i32)> {
        let mut first = 1;
        for leg in &self.path {
            if cycle < first + leg.cycles {
                return Some((leg.rows, leg.cols));
            }
            first += leg.cycles;
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scenario on another site: the square sheet of `sites/square.toml` with its map. The
    /// world is drilled on that lattice and built to that robot; a sleeved tube is drilled open
    /// and takes no claw, a tie rod's or an empty cell is plain sheet, a plugged tube is drawn
    /// plugged; a map off its lattice is refused naming its field, file and line; a site the
    /// simulator cannot drill (a map alone) is refused naming `site.sheet`.
    #[test]
    fn a_scenario_on_another_site_drills_its_lattice_and_builds_its_robot() {
        use sgloc_geometry::tubesheet::{PitchKind, TubeId};
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let dir = std::env::temp_dir().join(format!("sgloc-scenario-site-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let site = std::fs::read_to_string(repo.join("sites/square.toml"))
            .unwrap()
            .replace(
                "robot = \"square.robot.toml\"",
                &format!(
                    "robot = \"{}\"",
                    repo.join("sites/square.robot.toml").display()
                ),
            );
        let (sleeved, rod, empty, plugged) = (
            TubeId { row: 30, col: 50 },
            TubeId { row: 31, col: 50 },
            TubeId { row: 32, col: 50 },
            TubeId { row: 33, col: 50 },
        );
        let spec: SiteSpec = toml::from_str::<toml::Table>(&site).unwrap()["site"]
            .clone()
            .try_into()
            .unwrap();
        let lattice = spec.lattice().unwrap();
        let mut csv = String::from("row,col,x_mm,y_mm,status\n");
        for t in lattice.tubes() {
            let status = [
                (sleeved, "sleeved"),
                (rod, "tie_rod"),
                (empty, "no_tube"),
                (plugged, "plugged"),
            ]
            .iter()
            .find(|(id, _)| *id == t.id)
            .map_or("ok", |(_, s)| s);
            csv += &format!(
                "{},{},{:.3},{:.3},{status}\n",
                t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
            );
        }
        std::fs::write(dir.join("tubes.csv"), &csv).unwrap();
        let origin = dir.join("scene.toml").display().to_string();
        let text = format!(
            "{site}\n[sheet]\nmap = \"tubes.csv\"\n[install]\ntubes = [[26, 76], [26, 60], [21, 60], [21, 76]]\n[[path]]\ncols = 3\ncycles = 2\n"
        );
        let scenario = Scenario::parse(&text, &origin).unwrap();
        assert_eq!(
            (
                scenario.site_drawing.lattice.kind,
                scenario.site_drawing.lattice.pitch_mm
            ),
            (PitchKind::Square, 24.89)
        );
        let world = crate::world::World::new(&scenario).unwrap();
        assert_eq!(world.robot.nominal.claws[0].pattern_mm, [398.24, 124.45]);
        let sheet = &world.sheet;
        assert_eq!(
            sheet.drilled(sleeved),
            Some(false),
            "a sleeved tube is open"
        );
        assert!(!sheet.lattice.is_usable(sleeved), "and takes no claw");
        assert_eq!(
            (sheet.drilled(rod), sheet.drilled(empty)),
            (None, None),
            "rods' and empty cells are plain sheet"
        );
        assert_eq!(sheet.drilled(plugged), Some(true));
        assert!(
            (sheet.shell_radius_mm - 1630.0).abs() < 1e-9,
            "150 mm beyond the field: {}",
            sheet.shell_radius_mm
        );
        crate::plan::Session::plan(&scenario).unwrap();
        // A claw installed in the sleeved tube is refused.
        let e = Scenario::parse(
            &text
                .replace("[21, 60]", "[30, 50]")
                .replace("[26, 76], [26, 60]", "[35, 66], [35, 50]")
                .replace("[21, 76]", "[30, 66]"),
            &origin,
        )
        .and_then(|s| crate::plan::Session::plan(&s).map(|_| ()))
        .unwrap_err();
        assert!(format!("{e:#}").contains("R30C50"), "{e:#}");
        // A map off its lattice.
        let moved = csv.replacen(
            &format!(
                "{},{},",
                lattice.tubes()[7].id.row,
                lattice.tubes()[7].id.col
            ),
            "900,900,",
            1,
        );
        std::fs::write(dir.join("tubes.csv"), moved).unwrap();
        let e = format!("{:#}", Scenario::parse(&text, &origin).unwrap_err());
        assert!(
            e.contains("sheet.map") && e.contains("tubes.csv") && e.contains("line 9"),
            "{e}"
        );
        // A site whose sheet is a map alone: nothing to drill.
        let alone = "[site]\nsheet = \"tubes.csv\"\n";
        let e = format!("{:#}", Scenario::parse(alone, &origin).unwrap_err());
        assert!(e.contains("site.sheet") && e.contains("lattice"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn defaults_are_the_papers_forty_positions() {
        let s = Scenario::default();
        s.validate().unwrap();
        assert_eq!(s.cycles(), 40);
        assert_eq!(s.step(1), Some((0, 4)));
        assert_eq!(s.step(4), Some((-2, 0)));
        assert_eq!(s.step(40), Some((0, -4)));
        assert_eq!(s.step(41), None);
        assert!(
            (s.camera.fx_px() - 1300.0).abs() < 15.0,
            "{}",
            s.camera.fx_px()
        );
    }

    #[test]
    fn errors_name_the_field() {
        let e = Scenario::parse("[camera]\nwidth_px = \"wide\"\n", "s.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("s.toml") && e.contains("camera.width_px"), "{e}");
        let e = Scenario::parse("[render]\nsamples = 3\n", "s.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("samples"), "{e}");
        let e = Scenario::parse(
            "[[faults]]\nkind = \"cable\"\nclaws = [7]\ncycles = [1]\n",
            "s.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("faults[0]") && e.contains("claw 7"), "{e}");
        let e = Scenario::parse("[[faults]]\nkind = \"meteor\"\n", "s.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("meteor"), "{e}");
    }

    #[test]
    fn faults_parse() {
        let s = Scenario::parse(
            r#"
[[faults]]
kind = "cable"
claws = [2, 3]
cycles = [1]
[[faults]]
kind = "marker_shift"
claw = 1
offset_mm = [14.0, 0.0]
cycles = [2]
[[faults]]
kind = "camera_pan"
before_cycle = 3
pan_deg = 2.0
tilt_deg = -1.0
"#,
            "f.toml",
        )
        .unwrap();
        assert_eq!(s.faults.len(), 3);
        assert!(s.faults[0].cable_over(3, 1) && !s.faults[0].cable_over(1, 1));
    }
}
