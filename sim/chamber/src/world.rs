//! The world as it truly is: the sheet as drilled, the robot as built, the camera as mounted.
//! Drawn once per scenario from its seed. Only the simulator and scoring see this; the pipeline
//! gets the nominal drawings (the site's robot and sheet) and pixels.

use crate::rng::{gauss_from, hash, Rng};
use crate::scenario::Scenario;
use anyhow::{anyhow, Result};
use nalgebra::{Matrix3, Point2, Point3, Rotation3, Vector3};
use sgloc_geometry::pose::Pose;
use sgloc_geometry::robot::{ArmSpec, LegSpec, RobotModel};
use sgloc_geometry::tubesheet::{Lattice, PitchKind, TubeId};
use sgloc_geometry::CameraModel;

/// The sheet as drilled: the nominal lattice, each tube off its place by the drilling error.
#[derive(Debug, Clone)]
pub struct TrueSheet {
    pub lattice: Lattice,
    pub sigma_mm: f64,
    seed: u64,
    pub tube_outer_radius_mm: f64,
    pub tube_inner_radius_mm: f64,
    pub shell_radius_mm: f64,
    pub divider_half_thickness_mm: f64,
    /// Tubes with a plug in them (drawn so; the lattice excludes them too).
    pub plugged: std::sync::Arc<std::collections::HashSet<TubeId>>,
    /// Tubes drilled and open that the lattice excludes (sleeved: no claw anchors there).
    pub open: std::sync::Arc<std::collections::HashSet<TubeId>>,
    /// Every tube's true centre within the shell, worked out once (`tubes`).
    table: std::sync::Arc<TubeTable>,
}

/// The renderer's look-up of the sheet's tubes, by lattice cell (row and column from the
/// lattice's first): whether the tube is usable or plugged and where it truly is, computed once by
/// `TrueSheet::true_centre` (a ray meets the sheet millions of times a frame), and the lattice's
/// spacing and orientation as the renderer works them out.
#[derive(Clone)]
pub struct TubeTable {
    /// (dx, dy, odd column shift) and the orientation's (sin, cos).
    pub spacing: (f64, f64, f64),
    pub sin_cos: (f64, f64),
    first_cell: (i32, i32),
    cols: usize,
    rows: usize,
    centres: Vec<Option<TubeCell>>,
}

/// A drilled tube of the renderer's table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TubeCell {
    pub centre: Point2<f64>,
    pub plugged: bool,
}

impl std::fmt::Debug for TubeTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TubeTable({} x {} cells)", self.rows, self.cols)
    }
}

impl TubeTable {
    /// Cell (r, c)'s tube: `Some(None)` none drilled there, `Some(Some(cell))`, `None` outside
    /// the table (work it out).
    pub fn get(&self, r: i32, c: i32) -> Option<Option<TubeCell>> {
        let (r, c) = (
            i64::from(r) - i64::from(self.first_cell.0),
            i64::from(c) - i64::from(self.first_cell.1),
        );
        if r < 0 || c < 0 || r >= self.rows as i64 || c >= self.cols as i64 {
            return None;
        }
        Some(self.centres[r as usize * self.cols + c as usize])
    }
}

impl TrueSheet {
    /// Builds the sheet and its tube table (`plugged` tubes are in `lattice.excluded` too).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        lattice: Lattice,
        plugged: std::collections::HashSet<TubeId>,
        sigma_mm: f64,
        seed: u64,
        tube_outer_radius_mm: f64,
        tube_inner_radius_mm: f64,
        shell_radius_mm: f64,
        divider_half_thickness_mm: f64,
    ) -> Self {
        let empty = TubeTable {
            spacing: (0.0, 0.0, 0.0),
            sin_cos: (0.0, 1.0),
            first_cell: (0, 0),
            cols: 0,
            rows: 0,
            centres: Vec::new(),
        };
        let mut sheet = Self {
            lattice,
            sigma_mm,
            seed,
            tube_outer_radius_mm,
            tube_inner_radius_mm,
            shell_radius_mm,
            divider_half_thickness_mm,
            plugged: std::sync::Arc::new(plugged),
            open: Default::default(),
            table: std::sync::Arc::new(empty),
        };
        sheet.table = std::sync::Arc::new(sheet.build_table());
        sheet
    }

    /// The same sheet with `tubes` drilled and open though the lattice excludes them.
    pub fn with_open(mut self, tubes: Vec<TubeId>) -> Self {
        if tubes.is_empty() {
            return self;
        }
        self.open = std::sync::Arc::new(tubes.into_iter().collect());
        self.table = std::sync::Arc::new(self.build_table());
        self
    }

    fn build_table(&self) -> TubeTable {
        let l = &self.lattice;
        // The renderer's own expressions, so a looked-up value is the one it would compute.
        let spacing = match l.kind {
            PitchKind::Triangular => (l.pitch_mm * 3f64.sqrt() / 2.0, l.pitch_mm, l.pitch_mm / 2.0),
            PitchKind::Square => (l.pitch_mm, l.pitch_mm, 0.0),
        };
        let sin_cos = l.orientation_deg.to_radians().sin_cos();
        let (s, cth) = sin_cos;
        let centre = self.centre();
        let (vx, vy) = (centre.x - l.origin_mm[0], centre.y - l.origin_mm[1]);
        let (lx, ly) = (cth * vx + s * vy, -s * vx + cth * vy);
        let (half_cols, half_rows) = (
            (self.shell_radius_mm / spacing.0).ceil() as i32 + 3,
            (self.shell_radius_mm / spacing.1).ceil() as i32 + 3,
        );
        let first_cell = (
            (ly / spacing.1).round() as i32 - half_rows,
            (lx / spacing.0).round() as i32 - half_cols,
        );
        let (rows, cols) = ((2 * half_rows + 1) as usize, (2 * half_cols + 1) as usize);
        let mut centres = Vec::with_capacity(rows * cols);
        for r in 0..rows as i32 {
            for c in 0..cols as i32 {
                let tube = TubeId {
                    row: first_cell.0 + r + l.first_row,
                    col: first_cell.1 + c + l.first_col,
                };
                centres.push(self.drilled(tube).map(|plugged| TubeCell {
                    centre: self.true_centre(tube),
                    plugged,
                }));
            }
        }
        TubeTable {
            spacing,
            sin_cos,
            first_cell,
            cols,
            rows,
            centres,
        }
    }

    /// Whether a tube is drilled at `tube`, and then whether it is plugged.
    pub fn drilled(&self, tube: TubeId) -> Option<bool> {
        if self.plugged.contains(&tube) {
            Some(true)
        } else {
            (self.lattice.is_usable(tube) || self.open.contains(&tube)).then_some(false)
        }
    }

    /// The renderer's look-up of the tubes.
    pub fn tubes(&self) -> &TubeTable {
        &self.table
    }

    /// A number that changes with anything that changes how the sheet looks.
    pub fn key(&self) -> u64 {
        let sorted = |set: &std::collections::HashSet<TubeId>| {
            let mut v: Vec<(i32, i32)> = set.iter().map(|t| (t.row, t.col)).collect();
            v.sort_unstable();
            v
        };
        let (excluded, plugged, open) = (
            sorted(&self.lattice.excluded),
            sorted(&self.plugged),
            sorted(&self.open),
        );
        let lattice = Lattice {
            excluded: Default::default(),
            ..self.lattice.clone()
        };
        let text = format!(
            "{lattice:?}/{excluded:?}/{plugged:?}/{open:?}/{}/{}/{}/{}/{}/{}",
            self.sigma_mm,
            self.seed,
            self.tube_outer_radius_mm,
            self.tube_inner_radius_mm,
            self.shell_radius_mm,
            self.divider_half_thickness_mm
        );
        hash(&text.bytes().map(u64::from).collect::<Vec<_>>())
    }

    /// Where tube `id` really is.
    pub fn true_centre(&self, id: TubeId) -> Point2<f64> {
        let nominal = self.lattice.lattice_centre(id);
        if self.sigma_mm == 0.0 {
            return nominal;
        }
        let key = [self.seed, id.row as u64, id.col as u64];
        let h = |k: u64| hash(&[key[0], key[1], key[2], k]);
        nominal
            + nalgebra::Vector2::new(gauss_from(h(1), h(2)), gauss_from(h(3), h(4))) * self.sigma_mm
    }

    /// The usable tube nearest to a point, by the nominal lattice.
    pub fn nearest(&self, p: &Point2<f64>) -> Option<TubeId> {
        self.lattice.snap(p).map(|s| s.tube)
    }

    /// The drilled tube nearest to a point, plugged or not (what a probe guide faces).
    pub fn facing(&self, p: &Point2<f64>) -> Option<TubeId> {
        let mut drilled = self.lattice.clone();
        drilled
            .excluded
            .retain(|t| !self.plugged.contains(t) && !self.open.contains(t));
        drilled.snap(p).map(|s| s.tube)
    }

    /// Centre of the channel head (the tube field's centre).
    pub fn centre(&self) -> Point2<f64> {
        let c = self.lattice.outline.map_or([0.0, 0.0], |o| o.centre_mm);
        Point2::new(c[0], c[1])
    }

    pub fn lane_y_mm(&self) -> f64 {
        self.lattice.outline.map_or(0.0, |o| o.lane_y_mm)
    }
}

/// A marker as mounted on its leg's distal link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerMount {
    pub claw: u32,
    pub marker_id: u32,
    /// Marker centre from the claw axis, in the distal link's frame, mm.
    pub offset_mm: [f64; 2],
    /// Marker face below the sheet when the claw is anchored, mm.
    pub depth_mm: f64,
    /// Marker turned on the link, rad.
    pub yaw_rad: f64,
    /// Face tilt about the marker's x and y axes, rad.
    pub tilt_rad: [f64; 2],
}

/// The robot as built.
#[derive(Debug, Clone)]
pub struct TrueRobot {
    /// The drawing the pipeline uses.
    pub nominal: RobotModel,
    pub legs: Vec<LegSpec>,
    pub arm: ArmSpec,
    pub markers: Vec<MarkerMount>,
    pub marker_size_mm: f64,
}

/// The camera as mounted, before the pan/tilt head moves.
#[derive(Debug, Clone)]
pub struct TrueCamera {
    pub model: CameraModel,
    pub position_mm: Point3<f64>,
    /// Orientation at pan = tilt = 0: columns are the camera's x, y, z in world axes.
    pub world_from_camera_base: Rotation3<f64>,
}

impl TrueCamera {
    /// `camera_from_world` with the head at (pan, tilt): pan turns about the world's vertical
    /// axis, tilt about the camera's own x axis.
    pub fn camera_from_world(&self, pan_rad: f64, tilt_rad: f64) -> Pose {
        let world_from_camera = Rotation3::from_axis_angle(&Vector3::z_axis(), pan_rad)
            * self.world_from_camera_base
            * Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_rad);
        let rotation = world_from_camera.inverse();
        Pose {
            rotation,
            translation: -(rotation * self.position_mm.coords),
        }
    }
}

#[derive(Debug, Clone)]
pub struct World {
    pub sheet: TrueSheet,
    pub robot: TrueRobot,
    pub camera: TrueCamera,
    /// ArUco dictionary (OpenCV's enum value) the markers are printed from.
    pub dictionary: i32,
}

impl World {
    pub fn new(scenario: &Scenario) -> Result<Self> {
        let mut rng = Rng::new(scenario.seed, "world");
        let s = &scenario.sheet;
        // A tube map takes its plugged tubes, the cells it has no tube in and its sleeved
        // tubes off the lattice's claw places (a sleeved one is drawn open).
        let mut lattice = scenario.site_drawing.lattice.clone();
        let mut plugged = std::collections::HashSet::new();
        let mut sleeved = Vec::new();
        if let Some(map) = &s.map_tubes {
            plugged.extend(map.plugged.iter().copied());
            lattice.excluded.extend(
                map.plugged
                    .iter()
                    .chain(&map.not_drilled)
                    .chain(&map.no_claw)
                    .copied(),
            );
            sleeved.extend(map.no_claw.iter().copied());
        }
        let shell_radius_mm = s
            .shell_radius_mm
            .unwrap_or_else(|| lattice.outline.map_or(1700.0, |o| o.radius_mm + 150.0));
        let sheet = TrueSheet::new(
            lattice,
            plugged,
            s.tube_position_sigma_mm,
            hash(&[scenario.seed, 0x7475_6265]),
            s.tube_outer_diameter_mm / 2.0,
            s.tube_inner_diameter_mm / 2.0,
            shell_radius_mm,
            s.divider_thickness_mm / 2.0,
        )
        .with_open(sleeved);

        let nominal = scenario.site_drawing.robot.clone();
        if nominal.legs.len() != nominal.claws.len() {
            return Err(anyhow!("field `site.robot`: the simulator builds a robot with a leg for each claw ({} legs, {} claws)", nominal.legs.len(), nominal.claws.len()));
        }
        let b = &scenario.robot;
        let mut jitter = |length: f64| length + b.link_length_sigma_mm * rng.gauss();
        let legs: Vec<LegSpec> = nominal
            .legs
            .iter()
            .map(|l| LegSpec {
                link_lengths_mm: l.link_lengths_mm.iter().map(|&len| jitter(len)).collect(),
                ..l.clone()
            })
            .collect();
        let arm_nominal = nominal
            .arm
            .clone()
            .ok_or_else(|| anyhow!("the robot model has no arm"))?;
        let arm = ArmSpec {
            link_lengths_mm: [
                jitter(arm_nominal.link_lengths_mm[0]),
                jitter(arm_nominal.link_lengths_mm[1]),
            ],
            ..arm_nominal
        };
        let markers = nominal
            .claws
            .iter()
            .map(|c| MarkerMount {
                claw: c.claw,
                marker_id: c.marker_id,
                offset_mm: [
                    c.marker_offset_mm[0] + b.marker_position_sigma_mm * rng.gauss(),
                    c.marker_offset_mm[1] + b.marker_position_sigma_mm * rng.gauss(),
                ],
                depth_mm: c.marker_depth_mm + b.marker_depth_sigma_mm * rng.gauss(),
                yaw_rad: (b.marker_yaw_sigma_deg * rng.gauss()).to_radians(),
                tilt_rad: [
                    (b.marker_tilt_sigma_deg * rng.gauss()).to_radians(),
                    (b.marker_tilt_sigma_deg * rng.gauss()).to_radians(),
                ],
            })
            .collect();
        let robot = TrueRobot {
            marker_size_mm: nominal.marker_size_mm,
            nominal,
            legs,
            arm,
            markers,
        };

        let c = &scenario.camera;
        let fx = c.fx_px();
        let model = CameraModel::new(
            fx,
            fx,
            (c.width_px as f64 - 1.0) / 2.0 + c.principal_offset_px[0],
            (c.height_px as f64 - 1.0) / 2.0 + c.principal_offset_px[1],
            c.distortion_model()?,
            c.width_px,
            c.height_px,
        );
        let position = Point3::from(c.position_mm);
        let z = (Point3::from(c.look_at_mm) - position)
            .try_normalize(1e-9)
            .ok_or_else(|| anyhow!("camera.look_at_mm: must differ from camera.position_mm"))?;
        // Image x along the sheet's x axis as far as the optical axis allows.
        let x = (Vector3::x() - z * z.x)
            .try_normalize(1e-9)
            .ok_or_else(|| {
                anyhow!("camera.look_at_mm: the optical axis may not lie along the sheet's x axis")
            })?;
        let y = z.cross(&x);
        // Then turned about the optical axis by the mount's roll.
        let (sin, cos) = c.roll_deg.to_radians().sin_cos();
        let (x, y) = (x * cos + y * sin, y * cos - x * sin);
        let base = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        let camera = TrueCamera {
            model,
            position_mm: position,
            world_from_camera_base: base,
        };
        let dictionary = dictionary_id(&scenario.robot.dictionary)?;
        Ok(Self {
            sheet,
            robot,
            camera,
            dictionary,
        })
    }

    pub fn mount(&self, claw: u32) -> &MarkerMount {
        self.robot
            .markers
            .iter()
            .find(|m| m.claw == claw)
            .expect("every claw has a marker")
    }
}

/// OpenCV's `PREDEFINED_DICTIONARY_NAME` value of a dictionary name.
pub fn dictionary_id(name: &str) -> Result<i32> {
    const NAMES: [&str; 21] = [
        "DICT_4X4_50",
        "DICT_4X4_100",
        "DICT_4X4_250",
        "DICT_4X4_1000",
        "DICT_5X5_50",
        "DICT_5X5_100",
        "DICT_5X5_250",
        "DICT_5X5_1000",
        "DICT_6X6_50",
        "DICT_6X6_100",
        "DICT_6X6_250",
        "DICT_6X6_1000",
        "DICT_7X7_50",
        "DICT_7X7_100",
        "DICT_7X7_250",
        "DICT_7X7_1000",
        "DICT_ARUCO_ORIGINAL",
        "DICT_APRILTAG_16h5",
        "DICT_APRILTAG_25h9",
        "DICT_APRILTAG_36h10",
        "DICT_APRILTAG_36h11",
    ];
    NAMES
        .iter()
        .position(|n| *n == name)
        .map(|i| i as i32)
        .ok_or_else(|| {
            anyhow!("field `robot.dictionary`: `{name}` is not an OpenCV predefined dictionary")
        })
}
