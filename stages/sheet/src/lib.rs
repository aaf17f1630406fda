//! `sgloc-sheet`: the tube sheet as the second witness. It takes the newest frame at its own
//! pace (off the frame path: it never holds the chain), finds the tube openings, fits the
//! projected lattice with the calibrated camera and registers it on the site's sheet by the
//! cells it sees without a tube (the field's outline, the divider lane, cells not drilled) and
//! by the plugged tubes (`sgloc_geometry::registration`). It publishes `camera_from_world` on
//! the `sheet` topic (`SheetRegistration`, latched), absolute when one placement explains the
//! view clearly better than any other, relative when the view cannot tell. It reads no marker
//! and no install entry.

pub mod openings;

use anyhow::{anyhow, Result};
use nalgebra::{Matrix3, Matrix6, Point2, Point3};
use opencv::core::Mat;
use openings::{classify_cell, find_openings, is_plug_head, GrayView, OpeningSettings};
use serde::Deserialize;
use sgloc_domain::site::{load_camera, site_of};
use sgloc_geometry::registration::{
    camera_from_world, fit_lattice, neighbour_steps, register, tube_at, CellSeen, LatticeFit,
    LatticeOptions, ObservedCell, Registration, RegistrationRule, SheetGrid,
};
use sgloc_geometry::{CameraModel, Pose};
use sgloc_msgs::{
    PixelFormat, SheetRegistration, SheetState, SHEET_FLAG_FITS, SHEET_MARGIN_UNBOUNDED,
};
use sgloc_runtime::stage_api::{
    Context, FieldError, Filter, Frame, FramesIn, Output, PipelineConfig, PortSpec, Received,
    Sender, Stage,
};
use std::time::Instant;

fn default_min_margin() -> u32 {
    RegistrationRule::default().min_margin_cells
}
fn default_unexplained() -> f64 {
    RegistrationRule::default().max_unexplained_share
}
fn default_covered() -> f64 {
    RegistrationRule::default().max_covered_share
}
fn default_fit_rms() -> f64 {
    1.0
}
fn default_plug_proud() -> f64 {
    12.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SheetParams {
    /// Calibrated intrinsics (OpenCV or ROS YAML), the same file the extrinsics stage reads.
    pub camera: String,
    /// The tubes' bore, mm (the dark disc an opening shows).
    pub tube_inner_diameter_mm: f64,
    /// The tubes' outside, mm (the cladding ring around an opening starts past it).
    pub tube_outer_diameter_mm: f64,
    #[serde(default)]
    pub openings: OpeningSettings,
    /// A placement is absolute when the runner-up fails to explain this many more cells.
    #[serde(default = "default_min_margin")]
    pub min_margin_cells: u32,
    /// ... and the best leaves at most this share of the cells seen without an opening
    /// unexplained by what nothing in front of the sheet makes (an opening or a plug where the
    /// site has none) ...
    #[serde(default = "default_unexplained")]
    pub max_unexplained_share: f64,
    /// ... and at most this share in all, plain surface where the site has a tube counted too
    /// (the robot's body or a hose in front of the sheet, lit as bright as the cladding).
    #[serde(default = "default_covered")]
    pub max_covered_share: f64,
    /// Frames a second at most (0: as fast as it goes; it takes the newest frame each time).
    #[serde(default)]
    pub max_rate_hz: f64,
    /// The openings must fit the lattice to this RMS for an absolute registration, px (a good
    /// fit is 0.1-0.3 px: thousands of centroids through the calibrated camera).
    #[serde(default = "default_fit_rms")]
    pub max_fit_rms_px: f64,
    /// How far a plug's head may stand out of the sheet, mm: seen off its axis, the head is
    /// looked for along the line of sight up to this far out (0: plugs flush).
    #[serde(default = "default_plug_proud")]
    pub plug_max_proud_mm: f64,
}

/// The heights a proud plug's head is looked for at, mm apart (its middle, half a bore's radius
/// across, stays on the head between two of them at any angle up to 60 degrees off its axis).
const PLUG_HEIGHT_STEP_MM: f64 = 2.0;

/// A cell's centre this bright against the cladding is no bore (a bore is a tenth of it).
const NOT_A_BORE: f64 = 0.6;

/// What the sheet stage made of one frame.
#[derive(Debug, Clone)]
pub struct SheetOutcome {
    pub openings_px: Vec<Point2<f64>>,
    pub fit: Option<LatticeFit>,
    /// The cells the fit predicts, as the image shows them (cells it could not read left out).
    pub observed: Vec<ObservedCell>,
    pub registration: Option<Registration>,
    pub camera_from_world: Option<Pose>,
    pub state: SheetState,
    /// The openings fit the camera's projection of the lattice within `max_fit_rms_px`: the
    /// pose is the camera's (up to the placement when relative).
    pub fits: bool,
    /// Why the frame gave no registration.
    pub failure: Option<String>,
    /// How long each step took.
    pub timings: SheetTimings,
}

/// The time of each step of a frame, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SheetTimings {
    pub openings_ns: u64,
    pub lattice_ns: u64,
    pub cells_ns: u64,
    pub search_ns: u64,
}

/// The pure core: a frame's pixels in, the registration out.
pub struct SheetCore {
    camera: CameraModel,
    grid: SheetGrid,
    params: SheetParams,
}

impl SheetCore {
    pub fn new(camera: CameraModel, grid: SheetGrid, params: SheetParams) -> Self {
        Self {
            camera,
            grid,
            params,
        }
    }

    pub fn grid(&self) -> &SheetGrid {
        &self.grid
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    pub fn frame(&self, image: &Mat) -> Result<SheetOutcome> {
        let mut clock = Instant::now();
        let mut lap = || {
            let ns = clock.elapsed().as_nanos() as u64;
            clock = Instant::now();
            ns
        };
        let found = find_openings(image, &self.params.openings)?;
        let openings_ns = lap();
        let mut outcome = SheetOutcome {
            openings_px: found.centres_px.clone(),
            fit: None,
            observed: Vec::new(),
            registration: None,
            camera_from_world: None,
            state: SheetState::NotInView,
            fits: false,
            failure: None,
            timings: SheetTimings {
                openings_ns,
                ..Default::default()
            },
        };
        let fit = match fit_lattice(
            &self.camera,
            self.grid.kind,
            self.grid.pitch_mm,
            &found.centres_px,
            &LatticeOptions::default(),
        ) {
            Ok(fit) => fit,
            Err(e) => {
                outcome.failure = Some(e.to_string());
                outcome.timings.lattice_ns = lap();
                return Ok(outcome);
            }
        };
        outcome.timings.lattice_ns = lap();
        let view = GrayView::of(image)?;
        outcome.observed = self.observe(&view, &fit, &found.centres_px);
        outcome.timings.cells_ns = lap();
        let rule = RegistrationRule {
            min_margin_cells: self.params.min_margin_cells,
            max_unexplained_share: self.params.max_unexplained_share,
            max_covered_share: self.params.max_covered_share,
        };
        let registration = register(&self.grid, &outcome.observed, &rule);
        outcome.timings.search_ns = lap();
        if let Some(r) = &registration {
            outcome.camera_from_world = Some(camera_from_world(&fit, r));
            // A lattice the camera model does not fit (a calibration of another camera, a bad
            // lens model) cannot be trusted to have its cells right: never absolute.
            let fits = fit.rms_px <= self.params.max_fit_rms_px;
            outcome.fits = fits;
            outcome.state = if r.absolute && fits {
                SheetState::Absolute
            } else {
                SheetState::Relative
            };
            if r.absolute && !fits {
                outcome.failure = Some(format!(
                    "the openings fit the lattice to {:.2} px RMS, over max_fit_rms_px {:.2}: only relative (is params.camera this camera's calibration?)",
                    fit.rms_px, self.params.max_fit_rms_px
                ));
            }
        }
        outcome.registration = registration;
        outcome.fit = Some(fit);
        Ok(outcome)
    }

    /// Each cell the fit predicts: an opening where one was matched, else what the image shows
    /// there against the cladding level of the openings near it.
    fn observe(
        &self,
        view: &GrayView,
        fit: &LatticeFit,
        openings: &[Point2<f64>],
    ) -> Vec<ObservedCell> {
        let pose = &fit.camera_from_lattice;
        let cell_px = |a: i32, b: i32| {
            let p = fit.cell_mm(a, b);
            self.camera
                .project(&pose.transform(&Point3::new(p.x, p.y, 0.0)))
                .ok()
        };
        // Pixels per mm at a cell, from its neighbour's projection.
        let scale = |a: i32, b: i32, px: &Point2<f64>| {
            cell_px(a + 1, b).map(|q| (q - px).norm() / self.grid.pitch_mm)
        };
        let bore_mm = 0.5 * self.params.tube_inner_diameter_mm;
        let outer_mm = 0.5 * self.params.tube_outer_diameter_mm;
        // The cladding ring: halfway from a tube's outside to the middle between two tubes.
        let cladding_mm = outer_mm + 0.5 * (0.5 * self.grid.pitch_mm - outer_mm).max(0.5);
        // The cladding's level is a median over squares of about two tube spacings (64 px at
        // least): each holds a few openings whatever the lens and distance (a camera 0.7 m
        // below a 4K sensor sees the tubes 67 px apart).
        let mut spacings: Vec<f64> = fit
            .matched
            .iter()
            .step_by((fit.matched.len() / 64).max(1))
            .filter_map(|&(a, b, i)| scale(a, b, &openings[i]))
            .map(|s| s * self.grid.pitch_mm)
            .collect();
        spacings.sort_by(f64::total_cmp);
        let spacing_px = spacings.get(spacings.len() / 2).copied().unwrap_or(0.0);
        let mut levels = LevelGrid::new(view.width, view.height, (2.0 * spacing_px).max(64.0));
        let mut out = Vec::with_capacity(fit.matched.len() + fit.unmatched.len());
        for &(a, b, i) in &fit.matched {
            out.push(ObservedCell {
                a,
                b,
                seen: CellSeen::Open,
            });
            let px = openings[i];
            if let Some(s) = scale(a, b, &px) {
                if let Some((level, _)) = view.circle(&px, cladding_mm * s, 16) {
                    levels.add(&px, level);
                }
            }
        }
        let levels = levels.medians();
        // A plug standing proud: its head is nearer the camera than the sheet, so it is seen
        // off the cell's centre along the line of sight (and its side shows between). A cell
        // that cannot be read where the sheet is may be one: its head is looked for at heights
        // out to `plug_max_proud_mm`, towards the camera, in a cell amid openings (a cell under
        // the robot or a hose has none around it).
        let towards_camera = pose.inverse().translation.z.signum();
        let head_px = |a: i32, b: i32, h: f64| {
            let p = fit.cell_mm(a, b);
            self.camera
                .project(&pose.transform(&Point3::new(p.x, p.y, towards_camera * h)))
                .ok()
        };
        let open: std::collections::HashSet<(i32, i32)> =
            fit.matched.iter().map(|&(a, b, _)| (a, b)).collect();
        let ring = neighbour_steps(self.grid.kind);
        let amid_openings = |a: i32, b: i32| {
            2 * ring
                .iter()
                .filter(|(da, db)| open.contains(&(a + da, b + db)))
                .count()
                >= ring.len()
        };
        let heights: Vec<f64> = (1..)
            .map(|k| f64::from(k) * PLUG_HEIGHT_STEP_MM)
            .take_while(|h| *h <= self.params.plug_max_proud_mm + 1e-9)
            .collect();
        for &(a, b, px) in &fit.unmatched {
            let Some(s) = scale(a, b, &px) else { continue };
            let Some(level) = levels.near(&px) else {
                continue;
            };
            let mut seen = classify_cell(view, &px, bore_mm * s, cladding_mm * s, level);
            // (Not a bore whose opening was missed: that is dark at the cell's centre.)
            let no_bore = view
                .sample(px.x, px.y)
                .is_some_and(|v| v > NOT_A_BORE * level);
            if seen.is_none() && !heights.is_empty() && no_bore && amid_openings(a, b) {
                // Out to half a pitch off the cell: past it, the neighbour's.
                let within = |q: &Point2<f64>| (q - px).norm() <= 0.5 * self.grid.pitch_mm * s;
                if heights
                    .iter()
                    .filter_map(|&h| head_px(a, b, h))
                    .take_while(within)
                    .any(|q| is_plug_head(view, &q, bore_mm * s, level))
                {
                    seen = Some(CellSeen::Plugged);
                }
            }
            if let Some(seen) = seen {
                out.push(ObservedCell { a, b, seen });
            }
        }
        out
    }

    /// The message for an outcome.
    pub fn message(
        &self,
        outcome: &SheetOutcome,
        sequence: u64,
        capture_time_ns: u64,
        duration_ns: u64,
    ) -> SheetRegistration {
        let mut msg = SheetRegistration {
            sequence,
            capture_time_ns,
            state: outcome.state as u32,
            openings_found: outcome.openings_px.len() as u32,
            duration_ns,
            ..Default::default()
        };
        let (Some(fit), Some(r), Some(pose)) = (
            &outcome.fit,
            &outcome.registration,
            &outcome.camera_from_world,
        ) else {
            return msg;
        };
        msg.openings_matched = fit.matched.len() as u32;
        msg.informative_cells = r.informative_cells;
        msg.unexplained_cells = r.best.mismatches;
        msg.margin_cells = if r.runner_up.is_some() {
            r.margin
        } else {
            SHEET_MARGIN_UNBOUNDED
        };
        msg.lattice_turn = u32::from(r.best.turn);
        msg.rms_px = fit.rms_px;
        if outcome.fits {
            msg.flags |= SHEET_FLAG_FITS;
        }
        let rvec = pose.rvec();
        let centre = pose.inverse().translation;
        msg.camera_rvec = [rvec.x, rvec.y, rvec.z];
        msg.camera_tvec_mm = [pose.translation.x, pose.translation.y, pose.translation.z];
        msg.camera_position_mm = [centre.x, centre.y, centre.z];
        if let Some(c) = &fit.covariance {
            let c = world_covariance(c, fit, r) * fit.rms_px.max(0.05).powi(2);
            let mut k = 0;
            for row in 0..6 {
                for col in row..6 {
                    msg.covariance[k] = c[(row, col)];
                    k += 1;
                }
            }
        }
        msg
    }
}

/// The covariance of `camera_from_lattice`'s update carried to `camera_from_world`'s: a left
/// update (ω, v) of the first moves the second's translation by ω × (R·t_lattice_from_world)
/// as well.
fn world_covariance(c: &Matrix6<f64>, fit: &LatticeFit, r: &Registration) -> Matrix6<f64> {
    let lattice_from_world = r.world_from_lattice.inverse();
    let p = fit.camera_from_lattice.rotation * lattice_from_world.translation;
    let skew = Matrix3::new(0.0, -p.z, p.y, p.z, 0.0, -p.x, -p.y, p.x, 0.0);
    let mut j = Matrix6::identity();
    j.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-skew));
    j * c * j.transpose()
}

/// The cladding's grey level over the image: the median of the openings' rings in each
/// square of `size` px, looked up at the nearest square that has one.
struct LevelGrid {
    size: f64,
    cols: usize,
    rows: usize,
    values: Vec<Vec<f64>>,
}

struct Levels {
    size: f64,
    cols: usize,
    rows: usize,
    medians: Vec<Option<f64>>,
}

impl LevelGrid {
    fn new(width: usize, height: usize, size: f64) -> Self {
        let (cols, rows) = (
            (width as f64 / size).ceil() as usize,
            (height as f64 / size).ceil() as usize,
        );
        Self {
            size,
            cols,
            rows,
            values: vec![Vec::new(); cols * rows],
        }
    }

    fn index(size: f64, cols: usize, rows: usize, p: &Point2<f64>) -> (usize, usize) {
        (
            ((p.x / size) as usize).min(cols - 1),
            ((p.y / size) as usize).min(rows - 1),
        )
    }

    fn add(&mut self, p: &Point2<f64>, level: f64) {
        let (i, j) = Self::index(self.size, self.cols, self.rows, p);
        self.values[j * self.cols + i].push(level);
    }

    fn medians(mut self) -> Levels {
        let medians = self
            .values
            .iter_mut()
            .map(|v| {
                (v.len() >= 3).then(|| {
                    v.sort_by(f64::total_cmp);
                    v[v.len() / 2]
                })
            })
            .collect();
        Levels {
            size: self.size,
            cols: self.cols,
            rows: self.rows,
            medians,
        }
    }
}

impl Levels {
    /// The level of the nearest square with openings, at most three squares away.
    fn near(&self, p: &Point2<f64>) -> Option<f64> {
        let (i, j) = LevelGrid::index(self.size, self.cols, self.rows, p);
        for reach in 0..=3i64 {
            let mut found = Vec::new();
            for dj in -reach..=reach {
                for di in -reach..=reach {
                    if di.abs().max(dj.abs()) != reach {
                        continue;
                    }
                    let (x, y) = (i as i64 + di, j as i64 + dj);
                    if x < 0 || y < 0 || x >= self.cols as i64 || y >= self.rows as i64 {
                        continue;
                    }
                    if let Some(m) = self.medians[y as usize * self.cols + x as usize] {
                        found.push(m);
                    }
                }
            }
            if !found.is_empty() {
                found.sort_by(f64::total_cmp);
                return Some(found[found.len() / 2]);
            }
        }
        None
    }
}

pub struct SheetStage {
    core: SheetCore,
    min_interval_ns: u64,
    last_ns: Option<u64>,
    last_state: Option<SheetState>,
    last_failure: Option<String>,
}

const FRAMES: FramesIn = FramesIn::new("frames");
/// The sheet stage's niceness (the detect stage's background scan runs at 5).
const SHEET_NICE: libc::c_int = 10;
const SHEET: Output<SheetRegistration> = Output::new("sheet");

sgloc_runtime::outputs! {
    pub struct SheetOut {
        sheet(SHEET): Sender<SheetRegistration>,
    }
}

fn load(p: &SheetParams, config: &PipelineConfig) -> Result<(CameraModel, SheetGrid), FieldError> {
    let camera = load_camera(config, "camera", &p.camera)?;
    Ok((camera, site_grid(p, config)?))
}

/// The site's sheet as the search indexes it, with the settings checked against it; errors
/// name the field.
fn site_grid(p: &SheetParams, config: &PipelineConfig) -> Result<SheetGrid, FieldError> {
    let sheet = site_of(config)?.sheet(config)?;
    let grid = SheetGrid::new(&sheet).map_err(|e| FieldError::new("site.sheet", e.to_string()))?;
    for (field, v) in [
        ("tube_inner_diameter_mm", p.tube_inner_diameter_mm),
        ("tube_outer_diameter_mm", p.tube_outer_diameter_mm),
    ] {
        if !(v > 0.0 && v < grid.pitch_mm) {
            return Err(FieldError::new(
                field,
                format!(
                    "{v} mm: must be > 0 and under the sheet's pitch ({} mm)",
                    grid.pitch_mm
                ),
            ));
        }
    }
    if p.tube_inner_diameter_mm >= p.tube_outer_diameter_mm {
        return Err(FieldError::new(
            "tube_inner_diameter_mm",
            "must be under tube_outer_diameter_mm",
        ));
    }
    if !(p.max_unexplained_share >= 0.0 && p.max_unexplained_share < 1.0) {
        return Err(FieldError::new(
            "max_unexplained_share",
            "must be in [0, 1)",
        ));
    }
    if !(p.max_covered_share >= p.max_unexplained_share && p.max_covered_share < 1.0) {
        return Err(FieldError::new(
            "max_covered_share",
            "must be in [max_unexplained_share, 1)",
        ));
    }
    if p.max_fit_rms_px.is_nan() || p.max_fit_rms_px <= 0.0 {
        return Err(FieldError::new("max_fit_rms_px", "must be > 0"));
    }
    if !(0.0..=50.0).contains(&p.plug_max_proud_mm) {
        return Err(FieldError::new(
            "plug_max_proud_mm",
            "must be within 0..=50 mm (0: plugs flush)",
        ));
    }
    if p.max_rate_hz.is_nan() || p.max_rate_hz < 0.0 {
        return Err(FieldError::new("max_rate_hz", "must be >= 0 (0: no limit)"));
    }
    if !(p.openings.contrast > 0.0 && p.openings.contrast < 1.0) {
        return Err(FieldError::new("openings.contrast", "must be in (0, 1)"));
    }
    Ok(grid)
}

/// The sheet stage's core as pipeline file `config` declares it (its `[stages.sheet]` settings,
/// the site's sheet), seeing through `camera`: for tools that run the core in their own
/// process (an install trial, a bench) on the camera they calibrated.
pub fn core_from_config(config: &PipelineConfig, camera: CameraModel) -> Result<SheetCore> {
    let params: SheetParams = config.stage_params("sheet").map_err(|e| anyhow!("{e}"))?;
    let grid = site_grid(&params, config)
        .map_err(|e| anyhow!("{}: stages.sheet: {e}", config.path.display()))?;
    Ok(SheetCore::new(camera, grid, params))
}

impl Stage for SheetStage {
    type Params = SheetParams;
    type Outputs = SheetOut;
    const INPUTS: &'static [PortSpec] = &[FRAMES.spec()];
    const OUTPUTS: &'static [PortSpec] = &[SHEET.spec()];

    fn validate(p: &SheetParams, config: &PipelineConfig) -> Result<(), FieldError> {
        load(p, config).map(|_| ())
    }

    fn new(params: SheetParams, ctx: &mut Context) -> Result<Self> {
        let (camera, grid) = load(&params, &ctx.config)?;
        ctx.info(&format!(
            "sheet: {:?} lattice of pitch {} mm; absolute when the runner-up fails {} more cells and the best at most {:.0} % of the cells without an opening ({:.0} % counting plain surface where the site has a tube)",
            grid.kind,
            grid.pitch_mm,
            params.min_margin_cells,
            100.0 * params.max_unexplained_share,
            100.0 * params.max_covered_share
        ));
        // Below the frame path's share of the cores: the chain must not wait for the witness.
        // Safety: setpriority on this process, no pointers.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, SHEET_NICE) } != 0 {
            ctx.warn(&format!(
                "cannot lower the sheet stage's priority to nice {SHEET_NICE}: {}",
                std::io::Error::last_os_error()
            ));
        }
        let min_interval_ns = if params.max_rate_hz > 0.0 {
            (1e9 / params.max_rate_hz) as u64
        } else {
            0
        };
        Ok(Self {
            core: SheetCore::new(camera, grid, params),
            min_interval_ns,
            last_ns: None,
            last_state: None,
            last_failure: None,
        })
    }
}

sgloc_runtime::inputs! {
    pub enum SheetInput<'a> {
        Frames(FRAMES: Frame<'a>),
    }
}

impl Filter for SheetStage {
    type Input<'a> = SheetInput<'a>;

    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        out: &SheetOut,
        input: SheetInput<'s>,
        _sample: &Received<'s>,
    ) -> Result<()> {
        let SheetInput::Frames((header, pixels)) = input;
        if PixelFormat::from_u32(header.pixel_format) != Some(PixelFormat::Gray8) {
            return Err(anyhow!(
                "frame {}: the sheet stage reads grey frames (pixel format {})",
                header.sequence,
                header.pixel_format
            ));
        }
        let now = sgloc_msgs::monotonic_ns();
        if self
            .last_ns
            .is_some_and(|t| now.saturating_sub(t) < self.min_interval_ns)
        {
            return Ok(());
        }
        self.last_ns = Some(now);
        let camera = self.core.camera();
        if (header.width_px, header.height_px) != (camera.width_px, camera.height_px) {
            return Err(anyhow!(
                "frame {} is {}x{} but the camera calibration (params.camera) is of a {}x{} camera: no registration from it",
                header.sequence,
                header.width_px,
                header.height_px,
                camera.width_px,
                camera.height_px
            ));
        }
        // A read-only Mat header over the frame in shared memory: no copy.
        let image = unsafe {
            Mat::new_rows_cols_with_data_unsafe(
                header.height_px as i32,
                header.width_px as i32,
                opencv::core::CV_8UC1,
                pixels.as_ptr() as *mut _,
                header.stride_bytes as usize,
            )?
        };
        let started = Instant::now();
        let outcome = self.core.frame(&image)?;
        let duration_ns = started.elapsed().as_nanos() as u64;
        ctx.measure("sheet_registration", header.sequence, duration_ns);
        let msg = self.core.message(
            &outcome,
            header.sequence,
            header.capture_time_ns,
            duration_ns,
        );
        ctx.send(&out.sheet, &msg)?;
        ctx.set_frame_time(header.sequence, header.capture_time_ns);
        self.log(ctx, &outcome, &msg)?;
        Ok(())
    }
}

impl SheetStage {
    fn log(
        &mut self,
        ctx: &mut Context,
        outcome: &SheetOutcome,
        msg: &SheetRegistration,
    ) -> Result<()> {
        let changed = self.last_state != Some(outcome.state);
        if changed || (outcome.failure.is_some() && outcome.failure != self.last_failure) {
            let text = match (&outcome.registration, &outcome.failure) {
                (Some(r), _) => format!(
                    "frame {}: sheet {}: {} of {} openings on the lattice (RMS {:.3} px), {} cells seen without an opening, {} unexplained, the runner-up {}; camera at ({:.1}, {:.1}, {:.1}) mm",
                    msg.sequence,
                    outcome.state.name(),
                    msg.openings_matched,
                    msg.openings_found,
                    msg.rms_px,
                    r.informative_cells,
                    r.best.mismatches,
                    r.runner_up.map_or("fits nowhere".to_owned(), |p| format!("{} more unexplained", p.mismatches - r.best.mismatches)),
                    msg.camera_position_mm[0],
                    msg.camera_position_mm[1],
                    msg.camera_position_mm[2],
                ) + &outcome.failure.as_ref().map_or(String::new(), |why| format!("; {why}")),
                (None, Some(why)) => format!("frame {}: sheet not in view: {why}", msg.sequence),
                (None, None) => format!("frame {}: sheet not in view", msg.sequence),
            };
            if outcome.state == SheetState::Absolute {
                ctx.info(&text);
            } else {
                ctx.warn(&text);
            }
        }
        self.last_state = Some(outcome.state);
        self.last_failure = outcome.failure.clone();
        let rec = &ctx.rec;
        rec.log("sheet/state", &rerun::Scalars::single(f64::from(msg.state)))?;
        rec.log(
            "sheet/openings_found",
            &rerun::Scalars::single(f64::from(msg.openings_found)),
        )?;
        rec.log(
            "sheet/openings_matched",
            &rerun::Scalars::single(f64::from(msg.openings_matched)),
        )?;
        rec.log(
            "sheet/time_ms",
            &rerun::Scalars::single(msg.duration_ns as f64 / 1e6),
        )?;
        let t = outcome.timings;
        for (name, ns) in [
            ("openings", t.openings_ns),
            ("lattice", t.lattice_ns),
            ("cells", t.cells_ns),
            ("search", t.search_ns),
        ] {
            rec.log(
                format!("sheet/step_ms/{name}"),
                &rerun::Scalars::single(ns as f64 / 1e6),
            )?;
        }
        if let (Some(fit), Some(r)) = (&outcome.fit, &outcome.registration) {
            rec.log("sheet/rms_px", &rerun::Scalars::single(fit.rms_px))?;
            rec.log(
                "sheet/unexplained_cells",
                &rerun::Scalars::single(f64::from(r.best.mismatches)),
            )?;
            if r.runner_up.is_some() {
                rec.log(
                    "sheet/runner_up_margin_cells",
                    &rerun::Scalars::single(f64::from(r.margin)),
                )?;
            }
            // The openings on the lattice, and the cells read without one, over the image.
            let matched: Vec<[f32; 2]> = fit
                .matched
                .iter()
                .map(|&(_, _, i)| outcome.openings_px[i])
                .map(|p| [p.x as f32, p.y as f32])
                .collect();
            rec.log(
                "camera/image/sheet/openings",
                &rerun::Points2D::new(matched)
                    .with_radii([1.5f32])
                    .with_colors([rerun::Color::from_rgb(60, 200, 255)]),
            )?;
            // Each cell's pixel by its cell: a search per cell would be quadratic, every frame.
            let pixels: std::collections::HashMap<(i32, i32), Point2<f64>> = fit
                .unmatched
                .iter()
                .map(|&(a, b, px)| ((a, b), px))
                .collect();
            let read: Vec<(Point2<f64>, CellSeen)> = outcome
                .observed
                .iter()
                .filter(|c| c.seen != CellSeen::Open)
                .filter_map(|c| pixels.get(&(c.a, c.b)).map(|px| (*px, c.seen)))
                .collect();
            rec.log(
                "camera/image/sheet/cells_without_opening",
                &rerun::Points2D::new(read.iter().map(|(p, _)| [p.x as f32, p.y as f32]))
                    .with_radii([2.5f32])
                    .with_colors(read.iter().map(|(_, s)| match s {
                        CellSeen::Plugged => rerun::Color::from_rgb(255, 210, 0),
                        CellSeen::Empty | CellSeen::Open => rerun::Color::from_rgb(200, 90, 255),
                    })),
            )?;
            // A label every ten rows and columns of the registered sheet: what the camera says
            // each tube is.
            let mut labels = Vec::new();
            let mut points = Vec::new();
            for &(a, b, i) in &fit.matched {
                if let Some((id, _)) = tube_at(&self.core.grid, r, a, b) {
                    if id.row % 10 == 0 && id.col % 10 == 0 {
                        let p = outcome.openings_px[i];
                        points.push([p.x as f32, p.y as f32]);
                        labels.push(id.to_string());
                    }
                }
            }
            rec.log(
                "camera/image/sheet/tubes",
                &rerun::Points2D::new(points)
                    .with_labels(labels)
                    .with_radii([3.0f32])
                    .with_colors([if r.absolute {
                        rerun::Color::from_rgb(40, 220, 90)
                    } else {
                        rerun::Color::from_rgb(240, 140, 40)
                    }]),
            )?;
        }
        Ok(())
    }
}
