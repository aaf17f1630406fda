//! `sgloc-extrinsics`: holds `camera_from_world` and estimates every seen claw each frame.
//!
//! Inputs: `detections` (MarkerDetections), `joint_state` (JointState: anchored claws),
//! `gait_events` (GaitEvent), and two side inputs: `snapped` (the snap stage's SnappedClaws,
//! feedback for the dynamic update) and `install` (InstallEntry from `sgloc calibrate`).
//! Outputs: `claw_estimates` (ClawEstimates, one per frame) and `extrinsics`
//! (CameraExtrinsics, latched, on every change). The core is in [`core`].

pub mod core;
pub mod install;

use crate::core::{Change, ExtrinsicsCore, FrameInput, Method, SavedState, Settings};
use crate::install::{PendingInstall, SheetFix};
use anyhow::{anyhow, Result};
use nalgebra::Point2;
use serde::Deserialize;
use sgloc_domain::controller_join::ControllerJoin;
use sgloc_domain::site::{load_camera, site_of};
use sgloc_geometry::numbering::{Numbering, TubeNames};
use sgloc_geometry::{CameraModel, Pose, TubeId, TubeSheet};
use sgloc_msgs::Message as _;
use sgloc_msgs::{
    CameraExtrinsics, ClawEstimates, ExtrinsicsReason, GaitEvent, InstallCheck, InstallEntry,
    JointState, MarkerDetections, SheetRegistration, SheetState, SnappedClaws, INSTALL_DRY_RUN,
    INSTALL_FROM_SHEET, SHEET_FLAG_FITS,
};
use sgloc_runtime::stage_api::{
    Context, FieldError, Filter, Input, Output, PipelineConfig, PortSpec, Received, Sender, Stage,
};

fn default_sigma() -> f64 {
    0.1
}
fn default_move_px() -> f64 {
    4.0
}
fn default_sheet_move_px() -> f64 {
    0.5
}
fn default_move_frames() -> u32 {
    2
}
fn default_true() -> bool {
    true
}
fn default_install_rms() -> f64 {
    2.0
}
fn default_sheet_wait() -> f64 {
    3000.0
}
fn default_marker_offset() -> f64 {
    0.0
}

/// The operator's install entry in `pipeline.toml`: each claw's tube, by hand or from the
/// simulated scenario (the operator's count for a simulated session).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstallParams {
    /// The tubes of claws 1, 2, ... in order, as the plant writes them (`"R41C43"`,
    /// `"R3C60 HL"`); or `[row, col]` where the site keeps the sheet's own numbers.
    pub tubes: Option<Vec<TubeEntry>>,
    /// A scenario file whose `[install] tubes` are taken.
    pub scenario: Option<String>,
    /// `"sheet"`: no count; each claw's tube from the sheet stage's registration.
    pub from: Option<String>,
}

/// One claw's tube in an install entry.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum TubeEntry {
    /// The sheet's own numbers.
    Sheet([i32; 2]),
    /// As the plant writes it.
    Written(String),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtrinsicsParams {
    /// Calibrated intrinsics (OpenCV or ROS YAML), from `sgloc calibrate-intrinsics`.
    pub camera: String,
    /// `marker_pose` (the paper's) or `plane`.
    pub method: Method,
    #[serde(default = "default_true")]
    pub dynamic_update: bool,
    /// Corner noise for the covariances, px.
    #[serde(default = "default_sigma")]
    pub corner_sigma_px: f64,
    /// Shift of the anchored claws' markers that means the camera moved, px; 0 turns the watch off.
    #[serde(default = "default_move_px")]
    pub camera_move_threshold_px: f64,
    #[serde(default = "default_move_frames")]
    pub camera_move_frames: u32,
    /// How far the sheet's view may shift against the extrinsics before the camera counts as
    /// moved and is re-solved from the sheet, px; 0 leaves camera moves to the markers' watch.
    #[serde(default = "default_sheet_move_px")]
    pub sheet_move_threshold_px: f64,
    /// A claw standing in a known tube whose estimate sits farther than this off its centre,
    /// frame after frame, while the other claws sit on theirs, has its marker off its claw: the
    /// offset is learned, taken off its estimates and flagged, mm; 0 (the default) turns the
    /// watch off.
    #[serde(default = "default_marker_offset")]
    pub marker_offset_mm: f64,
    /// Without it the stage waits for `sgloc calibrate`.
    pub install: Option<InstallParams>,
    /// An install solve whose RMS corner error is above this is refused, naming the claw that
    /// fits worst, px.
    #[serde(default = "default_install_rms")]
    pub max_install_rms_px: f64,
    /// With a sheet stage connected, frames wait at most this long for its answer while an
    /// install is pending (after it, the install goes on unverified), ms.
    #[serde(default = "default_sheet_wait")]
    pub sheet_wait_ms: f64,
    /// How the controller's clock maps to the host's, and how long a frame waits for it.
    #[serde(default)]
    pub controller: sgloc_domain::controller::ControllerParams,
}

fn install_entry(
    p: &InstallParams,
    config: &PipelineConfig,
    names: &TubeNames,
) -> Result<PendingInstall, FieldError> {
    let tubes = match (&p.tubes, &p.scenario, p.from.as_deref()) {
        (Some(t), None, None) => {
            let mut tubes = Vec::with_capacity(t.len());
            for (k, entry) in t.iter().enumerate() {
                let field = format!("install.tubes[{k}]");
                tubes.push(match entry {
                    TubeEntry::Written(text) => names.parse(text).map(|id| [id.row, id.col]).map_err(|e| FieldError::new(field, format!("claw {}: {e}", k + 1)))?,
                    // A plant's row and column are not the sheet's: typed as numbers they
                    // would be read as the sheet's, so they are refused.
                    TubeEntry::Sheet(rc) if *names.numbering() == Numbering::default() => *rc,
                    TubeEntry::Sheet(rc) => {
                        return Err(FieldError::new(
                            field,
                            format!("claw {}: {rc:?} is the sheet's numbering; the site numbers its tubes `{}`: write the tube so", k + 1, names.numbering().format),
                        ))
                    }
                });
            }
            tubes
        }
        (None, Some(s), None) => {
            let path = config.resolve(s);
            scenario_install(&path)
                .map_err(|e| {
                    FieldError::new("install.scenario", format!("{}: {e}", path.display()))
                })?
                .tubes
        }
        (None, None, Some("sheet")) => return Ok(PendingInstall::FromSheet { dry_run: false }),
        (None, None, Some(other)) => {
            return Err(FieldError::new(
                "install.from",
                format!("`{other}`: the one source is \"sheet\""),
            ))
        }
        _ => {
            return Err(FieldError::new(
                "install",
                "give exactly one of `tubes`, `scenario` or `from = \"sheet\"`",
            ))
        }
    };
    Ok(PendingInstall::Entry(
        tubes
            .iter()
            .enumerate()
            .map(|(i, t)| {
                (
                    i as u32 + 1,
                    TubeId {
                        row: t[0],
                        col: t[1],
                    },
                )
            })
            .collect(),
    ))
}

/// A simulated session's install: the scenario file's `[install]` table, or the default the
/// simulator gives a scenario without one. Read here without the simulator (a plant build has
/// none); the rest of the scenario is not this stage's.
fn scenario_install(
    path: &std::path::Path,
) -> Result<sgloc_geometry::robot::Install, ScenarioInstallError> {
    #[derive(serde::Deserialize)]
    struct InstallOnly {
        #[serde(default)]
        install: sgloc_geometry::robot::Install,
    }
    let text = std::fs::read_to_string(path)?;
    Ok(toml::from_str::<InstallOnly>(&text)?.install)
}

/// Why a scenario's `[install]` could not be read.
#[derive(Debug, thiserror::Error)]
enum ScenarioInstallError {
    #[error(transparent)]
    Read(#[from] std::io::Error),
    #[error(transparent)]
    Parse(#[from] toml::de::Error),
}

struct Loaded {
    camera: CameraModel,
    robot: sgloc_geometry::robot::RobotModel,
    sheet: TubeSheet,
    names: TubeNames,
    install: Option<PendingInstall>,
}

fn load(p: &ExtrinsicsParams, config: &PipelineConfig) -> Result<Loaded, FieldError> {
    let camera = load_camera(config, "camera", &p.camera)?;
    let site = site_of(config)?;
    let robot = site.robot(config)?;
    let sheet = site.sheet(config)?;
    let names = site.names(&sheet)?;
    if p.corner_sigma_px.is_nan() || p.corner_sigma_px <= 0.0 {
        return Err(FieldError::new("corner_sigma_px", "must be > 0"));
    }
    if p.camera_move_threshold_px.is_nan() || p.camera_move_threshold_px < 0.0 {
        return Err(FieldError::new(
            "camera_move_threshold_px",
            "must be >= 0 (0: off)",
        ));
    }
    if p.sheet_move_threshold_px.is_nan() || p.sheet_move_threshold_px < 0.0 {
        return Err(FieldError::new(
            "sheet_move_threshold_px",
            "must be >= 0 (0: off)",
        ));
    }
    if !(p.marker_offset_mm.is_finite() && p.marker_offset_mm >= 0.0) {
        return Err(FieldError::new("marker_offset_mm", "must be >= 0 (0: off)"));
    }
    p.controller.check()?;
    if p.max_install_rms_px.is_nan() || p.max_install_rms_px <= 0.0 {
        return Err(FieldError::new("max_install_rms_px", "must be > 0"));
    }
    if p.sheet_wait_ms.is_nan() || p.sheet_wait_ms < 0.0 {
        return Err(FieldError::new("sheet_wait_ms", "must be >= 0"));
    }
    let install = p
        .install
        .as_ref()
        .map(|i| install_entry(i, config, &names))
        .transpose()?;
    if let Some(PendingInstall::Entry(tubes)) = &install {
        let mut probe = ExtrinsicsCore::new(
            camera.clone(),
            robot.clone(),
            sheet.clone(),
            settings(p, false),
        )
        .with_names(names.clone());
        probe
            .set_install(tubes.clone())
            .map_err(|e| FieldError::new("install", e.to_string()))?;
        let verdict = install::pattern_check(&robot, &sheet, tubes);
        if let Some(off) = install::OffPattern::of(&verdict) {
            return Err(FieldError::new(
                "install",
                install::pattern_refusal(&off, tubes, &names, false),
            ));
        }
    }
    Ok(Loaded {
        camera,
        robot,
        sheet,
        names,
        install,
    })
}

/// The core's settings from the stage's parameters (`sheet_connected`: a sheet stage feeds it).
pub fn settings(p: &ExtrinsicsParams, sheet_connected: bool) -> Settings {
    Settings {
        max_install_rms_px: p.max_install_rms_px,
        sheet_connected,
        method: p.method,
        dynamic_update: p.dynamic_update,
        corner_sigma_px: p.corner_sigma_px,
        camera_move_threshold_px: p.camera_move_threshold_px,
        camera_move_frames: p.camera_move_frames,
        sheet_move_threshold_px: p.sheet_move_threshold_px,
        marker_offset_mm: p.marker_offset_mm,
    }
}

pub struct ExtrinsicsStage {
    core: ExtrinsicsCore,
    /// The controller's readings and events on the host's clock, and the frames whose robot
    /// state is not known yet; `None` without a controller (then every claw counts as
    /// anchored).
    controller: Option<ControllerJoin<MarkerDetections>>,
    camera: CameraModel,
    last_published: Option<CameraExtrinsics>,
    /// Frames held for the sheet's answer while an install is pending, with when they came.
    held: std::collections::VecDeque<(
        MarkerDetections,
        Option<Option<sgloc_domain::controller::RobotAt>>,
        std::time::Instant,
    )>,
    sheet_wait: std::time::Duration,
}

const DETECTIONS: Input<MarkerDetections> = Input::new("detections");
const JOINTS: Input<JointState> = Input::new("joint_state");
const GAIT: Input<GaitEvent> = Input::new("gait_events");
const SNAPPED: Input<SnappedClaws> = Input::new("snapped");
const INSTALL: Input<InstallEntry> = Input::new("install");
const SHEET: Input<SheetRegistration> = Input::new("sheet");
const INSTALL_CHECK: Output<InstallCheck> = Output::new("install_check");
const ESTIMATES: Output<ClawEstimates> = Output::new("claw_estimates");
const EXTRINSICS: Output<CameraExtrinsics> = Output::new("extrinsics");

sgloc_runtime::outputs! {
    pub struct ExtrinsicsOut {
        estimates(ESTIMATES): Sender<ClawEstimates>,
        extrinsics(EXTRINSICS): Sender<CameraExtrinsics>,
        install_check(INSTALL_CHECK): Option<Sender<InstallCheck>>,
    }
}

impl Stage for ExtrinsicsStage {
    type Params = ExtrinsicsParams;
    type Outputs = ExtrinsicsOut;
    const INPUTS: &'static [PortSpec] = &[
        DETECTIONS.spec(),
        JOINTS.spec(),
        GAIT.spec(),
        SNAPPED.spec().feedback(),
        INSTALL.spec().side(),
        SHEET.spec().side(),
    ];
    const OUTPUTS: &'static [PortSpec] = &[
        ESTIMATES.spec(),
        EXTRINSICS.spec(),
        INSTALL_CHECK.spec().optional(),
    ];

    fn validate(p: &ExtrinsicsParams, config: &PipelineConfig) -> Result<(), FieldError> {
        load(p, config).map(|_| ())
    }

    fn new(params: ExtrinsicsParams, ctx: &mut Context) -> Result<Self> {
        let loaded = load(&params, &ctx.config)?;
        let sheet_connected = ctx.has_input(&SHEET);
        let mut core = ExtrinsicsCore::new(
            loaded.camera.clone(),
            loaded.robot,
            loaded.sheet.clone(),
            settings(&params, sheet_connected),
        )
        .with_names(loaded.names.clone());
        // A restart takes up the extrinsics it had (the runtime's resume state, as every stage's).
        let saved: Option<SavedState> = ctx.load_state()?;
        match &saved {
            Some(s) => {
                core.resume(s);
                ctx.warn(&format!(
                    "resuming from {}: extrinsics version {} of frame {} ({}), {} claws in known tubes",
                    ctx.state_path().display(),
                    s.version,
                    s.sequence,
                    s.reason,
                    s.known.len()
                ));
            }
            None => match loaded.install {
                Some(PendingInstall::Entry(tubes)) => {
                    let text: Vec<String> =
                        tubes.iter().map(|(c, t)| format!("claw {c} {t}")).collect();
                    ctx.info(&format!(
                        "install entry from pipeline.toml: {}",
                        text.join(", ")
                    ));
                    core.set_install(tubes)
                        .map_err(|e| anyhow!("install: {e}"))?;
                }
                Some(PendingInstall::FromSheet { .. }) => {
                    ctx.info("install from the sheet (pipeline.toml): each claw's tube from the sheet's registration");
                    core.set_install_from_sheet(false);
                }
                None => ctx.info("no install entry: waiting for `sgloc calibrate`"),
            },
        }
        ctx.info(&format!(
            "method {:?}, dynamic update {}, camera-move watch {} px over {} frames, markers off their claws watched past {} mm",
            params.method,
            params.dynamic_update,
            params.camera_move_threshold_px,
            params.camera_move_frames,
            params.marker_offset_mm
        ));
        log_sheet(ctx, &loaded.sheet)?;
        let joints_connected = ctx.has_input(&JOINTS);
        let events_connected = ctx.has_input(&GAIT);
        let controller =
            joints_connected.then(|| ControllerJoin::new(ctx, params.controller, events_connected));
        if sheet_connected {
            ctx.info(&format!(
                "the sheet stage checks every install entry; while one is pending a frame waits at most {} ms for its answer",
                params.sheet_wait_ms
            ));
        }
        Ok(Self {
            core,
            controller,
            camera: loaded.camera,
            last_published: None,
            held: Default::default(),
            sheet_wait: std::time::Duration::from_secs_f64(params.sheet_wait_ms / 1e3),
        })
    }

    fn on_start(&mut self, ctx: &mut Context, out: &ExtrinsicsOut) -> Result<()> {
        // A restarted stage publishes what it resumed at once (latched for late readers).
        if let Some(c) = self.core.current().cloned() {
            let change = Change {
                current: Some(c.clone()),
                missing_claws: Vec::new(),
                reason: ExtrinsicsReason::Resumed,
                sequence: c.sequence,
                capture_time_ns: c.capture_time_ns,
                message: "resumed".into(),
                refused: false,
            };
            self.publish(ctx, out, &change)?;
        }
        Ok(())
    }

    fn on_end(&mut self, ctx: &mut Context, out: &ExtrinsicsOut) -> Result<()> {
        self.release(ctx, out, true)?;
        self.release_held(ctx, out, true)?;
        // The clock map as the session left it (the first estimate is one message's delay).
        if let Some(c) = &self.controller {
            c.log_end(ctx);
        }
        Ok(())
    }
}

sgloc_runtime::inputs! {
    pub enum ExtrinsicsInput<'a> {
        Detections(DETECTIONS: &'a MarkerDetections),
        Joints(JOINTS: &'a JointState),
        Gait(GAIT: &'a GaitEvent),
        Snapped(SNAPPED: &'a SnappedClaws),
        Install(INSTALL: &'a InstallEntry),
        Sheet(SHEET: &'a SheetRegistration),
    }
}

impl Filter for ExtrinsicsStage {
    type Input<'a> = ExtrinsicsInput<'a>;

    fn on_input<'s>(
        &mut self,
        ctx: &mut Context,
        out: &ExtrinsicsOut,
        input: ExtrinsicsInput<'s>,
        sample: &Received<'s>,
    ) -> Result<()> {
        match input {
            ExtrinsicsInput::Detections(d) => {
                let d = *d;
                match self.controller.as_mut() {
                    // Without a controller every claw counts as anchored: nothing to wait for.
                    None => self.process(ctx, out, &d, None),
                    Some(c) => {
                        c.push(d, d.capture_time_ns);
                        self.release(ctx, out, false)
                    }
                }
            }
            ExtrinsicsInput::Joints(j) => {
                if let Some(c) = self.controller.as_mut() {
                    c.reading(ctx, j, sample.published_ns);
                }
                self.release(ctx, out, false)
            }
            ExtrinsicsInput::Gait(g) => {
                if let Some(c) = self.controller.as_mut() {
                    c.event(g, sample.published_ns);
                }
                self.release(ctx, out, false)
            }
            ExtrinsicsInput::Snapped(s) => {
                self.log_snapped_in_image(ctx, s)?;
                let change = self.core.snapped(s);
                self.record_solves(ctx, s.sequence);
                match change {
                    Some(change) => self.apply(ctx, out, &change),
                    None => Ok(()),
                }
            }
            ExtrinsicsInput::Install(e) => self.take_install_entry(ctx, e),
            ExtrinsicsInput::Sheet(r) => {
                if let (Some(state), false) = (SheetState::from_u32(r.state), r.is_end_of_stream())
                {
                    let camera_from_world =
                        Pose::from_rvec_tvec(r.camera_rvec.into(), r.camera_tvec_mm.into());
                    if let Some(shift_px) = self.core.set_sheet(SheetFix {
                        camera_from_world,
                        state,
                        fits: r.flags & SHEET_FLAG_FITS != 0,
                        sequence: r.sequence,
                        capture_time_ns: r.capture_time_ns,
                    }) {
                        ctx.set_frame_time(r.sequence, r.capture_time_ns);
                        ctx.rec.log(
                            "extrinsics/sheet_shift_px",
                            &rerun::Scalars::single(shift_px),
                        )?;
                    }
                }
                self.release_held(ctx, out, false)
            }
        }
    }

    fn on_inputs_ended(&mut self, ctx: &mut Context, out: &ExtrinsicsOut) -> Result<()> {
        self.release(ctx, out, true)?;
        self.release_held(ctx, out, true)
    }
}

impl ExtrinsicsStage {
    /// An install entry from `sgloc calibrate`: the claws' tubes, or "from the sheet".
    fn take_install_entry(&mut self, ctx: &mut Context, e: &InstallEntry) -> Result<()> {
        if e.flags & INSTALL_FROM_SHEET != 0 {
            let dry_run = e.flags & INSTALL_DRY_RUN != 0;
            ctx.info(if dry_run {
                "`sgloc calibrate`: which tubes does the sheet see the claws in?"
            } else {
                "install from the sheet (`sgloc calibrate --confirm`)"
            });
            self.core.set_install_from_sheet(dry_run);
            return Ok(());
        }
        let tubes: Vec<(u32, TubeId)> = e
            .claws()
            .iter()
            .map(|c| {
                (
                    c.claw,
                    TubeId {
                        row: c.tube_row,
                        col: c.tube_col,
                    },
                )
            })
            .collect();
        let text: Vec<String> = tubes.iter().map(|(c, t)| format!("claw {c} {t}")).collect();
        match self.core.set_install(tubes) {
            Ok(()) => ctx.info(&format!(
                "install entry from `sgloc calibrate`: {}",
                text.join(", ")
            )),
            Err(why) => ctx.error(&format!("install entry refused: {why}")),
        }
        Ok(())
    }
}

impl ExtrinsicsStage {
    /// The snapped claws' tubes projected back into the camera image (at their marker's
    /// depth, with the extrinsics the frame was estimated with), over the detected markers: a
    /// tube off its marker is a wrong tube the operator sees.
    fn log_snapped_in_image(&self, ctx: &mut Context, s: &SnappedClaws) -> Result<()> {
        let Some(current) = self.core.current() else {
            return Ok(());
        };
        let mut points = Vec::new();
        let mut labels = Vec::new();
        for c in s
            .claws()
            .iter()
            .filter(|c| c.claw_flags & sgloc_msgs::CLAW_SNAPPED != 0)
        {
            let depth = self
                .core
                .robot()
                .claw(c.claw)
                .map_or(0.0, |spec| spec.marker_depth_mm);
            let world = nalgebra::Point3::new(c.snapped_mm[0], c.snapped_mm[1], -depth);
            if let Ok(px) = self
                .camera
                .project(&current.camera_from_world.transform(&world))
            {
                points.push([px.x as f32, px.y as f32]);
                let review = if c.claw_flags & sgloc_msgs::CLAW_NEEDS_REVIEW != 0 {
                    " (review)"
                } else {
                    ""
                };
                labels.push(format!(
                    "claw {} {}{review}",
                    c.claw,
                    self.core.names().label(TubeId {
                        row: c.tube_row,
                        col: c.tube_col
                    })
                ));
            }
        }
        ctx.set_frame_time(s.sequence, s.capture_time_ns);
        ctx.rec.log(
            "camera/image/snapped_tubes",
            &rerun::Points2D::new(points)
                .with_labels(labels)
                .with_radii([6.0f32])
                .with_colors([rerun::Color::from_rgb(40, 170, 80)]),
        )?;
        Ok(())
    }

    /// The solves' durations, in the stage's measurements (`sgloc eval`'s timing).
    fn record_solves(&mut self, ctx: &mut Context, sequence: u64) {
        for ns in self.core.take_solve_ns() {
            ctx.measure("extrinsics_solve", sequence, ns);
        }
    }

    /// Hands on every waiting frame whose robot state is known (or waited long enough), in
    /// order; `all` at the end of the stream.
    fn release(&mut self, ctx: &mut Context, out: &ExtrinsicsOut, all: bool) -> Result<()> {
        let Some(controller) = self.controller.as_mut() else {
            return Ok(());
        };
        for r in controller.ready(ctx, all) {
            let d = r.frame;
            let robot = match r.robot {
                Ok(at) => Some(at),
                Err(why) => {
                    ctx.set_frame_time(d.sequence, d.capture_time_ns);
                    ctx.warn(&format!(
                        "frame {}: {why}: no claw taken as anchored",
                        d.sequence
                    ));
                    None
                }
            };
            self.process(ctx, out, &d, Some(robot))?;
        }
        Ok(())
    }

    /// One frame, or held for the sheet's answer while an install waits for it (frames stay
    /// in order: once one is held, the ones after it are too).
    fn process(
        &mut self,
        ctx: &mut Context,
        out: &ExtrinsicsOut,
        d: &MarkerDetections,
        robot: Option<Option<sgloc_domain::controller::RobotAt>>,
    ) -> Result<()> {
        if !self.held.is_empty() || self.core.install_waits_for_sheet(d.sequence) {
            self.held.push_back((*d, robot, std::time::Instant::now()));
            return self.release_held(ctx, out, false);
        }
        self.process_now(ctx, out, d, robot)
    }

    /// Hands on the held frames the sheet has answered for, and those that waited
    /// `sheet_wait_ms` (the install goes on unverified); `all` at the end of the stream.
    fn release_held(&mut self, ctx: &mut Context, out: &ExtrinsicsOut, all: bool) -> Result<()> {
        while let Some((d, _, since)) = self.held.front() {
            let waited = since.elapsed() >= self.sheet_wait;
            if !all && !waited && self.core.install_waits_for_sheet(d.sequence) {
                break;
            }
            if waited && self.core.install_waits_for_sheet(d.sequence) {
                ctx.set_frame_time(d.sequence, d.capture_time_ns);
                ctx.warn(&format!(
                    "frame {}: the sheet stage gave no answer for it within {} ms: the install is checked without it",
                    d.sequence,
                    self.sheet_wait.as_millis()
                ));
            }
            let (d, robot, _) = self.held.pop_front().expect("a held frame");
            self.process_now(ctx, out, &d, robot)?;
        }
        Ok(())
    }

    /// One frame. `robot`: `None` without a controller, `Some(None)` when its state at this
    /// frame is not known.
    fn process_now(
        &mut self,
        ctx: &mut Context,
        out: &ExtrinsicsOut,
        d: &MarkerDetections,
        robot: Option<Option<sgloc_domain::controller::RobotAt>>,
    ) -> Result<()> {
        let (sequence, capture_time_ns) = (d.sequence, d.capture_time_ns);
        // The robot's state at a frame the controller did not cover (it is restarting) is
        // unknown: a claw may be stepping, so none is taken as anchored (none is held in its
        // tube, and the markers' moving is not read as a camera move) until it is back.
        let (anchored_mask, gait) = match robot {
            None => (None, Vec::new()),
            Some(None) => (Some(0), Vec::new()),
            Some(Some(r)) => (Some(r.joints.anchored_mask), r.events),
        };
        ctx.set_frame_time(sequence, capture_time_ns);
        let mut markers = Vec::new();
        for m in d.markers() {
            if m.corners_px.iter().flatten().all(|v| v.is_finite()) {
                markers.push((m.marker_id, m.corners_px.map(|c| Point2::new(c[0], c[1]))));
            } else {
                ctx.warn(&format!(
                    "frame {sequence}: marker {} has non-finite corners; skipped",
                    m.marker_id
                ));
            }
        }
        let input = FrameInput {
            sequence,
            capture_time_ns,
            markers,
            anchored_mask,
            gait,
        };
        let done = self.core.frame(&input);
        if let Some(check) = &done.install_check {
            if let Some(install_check) = &out.install_check {
                ctx.send(install_check, check)?;
            }
        }
        for cycle in &done.unchecked_cycles {
            ctx.warn(&format!(
                "frame {sequence}: cycle {cycle} completed and a claw stepped again with no frame between (the camera or the controller was away): cycle {cycle} has no check"
            ));
        }
        for ns in &done.claw_estimate_ns {
            ctx.measure("claw_estimate", sequence, *ns);
        }
        self.record_solves(ctx, sequence);
        for change in &done.changes {
            self.apply(ctx, out, change)?;
        }
        for review in &done.reviews {
            ctx.warn(&format!("REVIEW {review}"));
        }
        ctx.send(&out.estimates, &done.estimates)?;
        let rec = &ctx.rec;
        let points: Vec<[f32; 3]> = done
            .claws
            .iter()
            .map(|(_, e)| [e.position_mm.x as f32, e.position_mm.y as f32, 0.0])
            .collect();
        rec.log(
            "world/claws/estimates",
            &rerun::Points3D::new(points)
                .with_labels(done.claws.iter().map(|(c, _)| format!("claw {c}")))
                .with_radii([4.0f32])
                .with_colors([rerun::Color::from_rgb(255, 160, 0)]),
        )?;
        for (claw, e) in &done.claws {
            rec.log(
                format!("extrinsics/claw{claw}/sigma_mm"),
                &rerun::Scalars::single(e.sigma_max_mm()),
            )?;
            rec.log(
                format!("extrinsics/claw{claw}/marker_rms_px"),
                &rerun::Scalars::single(e.rms_px),
            )?;
            // How far its marker sits off its claw (0 while none is known).
            let offset_mm = self
                .core
                .marker_offsets()
                .get(claw)
                .map_or(0.0, |o| o.offset_marker_mm.norm());
            rec.log(
                format!("extrinsics/claw{claw}/marker_offset_mm"),
                &rerun::Scalars::single(offset_mm),
            )?;
        }
        if let Some(shift) = done.shift_px {
            rec.log(
                "extrinsics/anchored_marker_shift_px",
                &rerun::Scalars::single(shift),
            )?;
        }
        Ok(())
    }

    fn apply(&mut self, ctx: &mut Context, out: &ExtrinsicsOut, change: &Change) -> Result<()> {
        ctx.set_frame_time(change.sequence, change.capture_time_ns);
        if change.refused {
            ctx.error(&change.message);
        } else if change.reason == ExtrinsicsReason::Waiting {
            ctx.warn(&change.message);
        } else {
            ctx.info(&change.message);
        }
        self.publish(ctx, out, change)?;
        if change.reason != ExtrinsicsReason::Waiting {
            if let Some(state) = self.core.save() {
                // Written before anything else happens, and atomically: a kill now leaves the
                // old state or the new one, never half of one.
                ctx.save_state(&state)?;
            }
        }
        Ok(())
    }

    fn publish(&mut self, ctx: &mut Context, out: &ExtrinsicsOut, change: &Change) -> Result<()> {
        let mut msg = CameraExtrinsics {
            sequence: change.sequence,
            capture_time_ns: change.capture_time_ns,
            reason: change.reason as u32,
            missing_claws_mask: change
                .missing_claws
                .iter()
                .filter(|c| (1..=32).contains(*c))
                .fold(0, |m, c| m | 1 << (c - 1)),
            ..Default::default()
        };
        if let Some(c) = &change.current {
            let rvec = c.camera_from_world.rvec();
            let t = c.camera_from_world.translation;
            let centre = c.camera_from_world.inverse().translation;
            msg.version = c.version;
            msg.points_used = c.points_used;
            msg.rms_px = c.rms_px;
            msg.camera_rvec = [rvec.x, rvec.y, rvec.z];
            msg.camera_tvec_mm = [t.x, t.y, t.z];
            msg.camera_position_mm = [centre.x, centre.y, centre.z];
            log_camera(ctx, &self.camera, &c.camera_from_world)?;
            ctx.rec
                .log("extrinsics/rms_px", &rerun::Scalars::single(c.rms_px))?;
            ctx.rec.log(
                "extrinsics/version",
                &rerun::Scalars::single(c.version as f64),
            )?;
        }
        if self
            .last_published
            .as_ref()
            .is_some_and(|last| *last == msg)
        {
            return Ok(());
        }
        ctx.send(&out.extrinsics, &msg)?;
        self.last_published = Some(msg);
        Ok(())
    }
}

/// The camera in the world view: where it is and what it sees.
fn log_camera(ctx: &Context, camera: &CameraModel, camera_from_world: &Pose) -> Result<()> {
    let world_from_camera = camera_from_world.inverse();
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&world_from_camera.rotation);
    let t = world_from_camera.translation;
    ctx.rec.log(
        "world/camera",
        &rerun::Transform3D::from_translation_rotation(
            [t.x as f32, t.y as f32, t.z as f32],
            rerun::Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32]),
        ),
    )?;
    ctx.rec.log(
        "world/camera",
        &rerun::Pinhole::new([
            [camera.fx as f32, 0.0, 0.0],
            [0.0, camera.fy as f32, 0.0],
            [camera.cx as f32, camera.cy as f32, 1.0],
        ])
        .with_resolution([camera.width_px as f32, camera.height_px as f32])
        .with_image_plane_distance(300.0f32),
    )?;
    Ok(())
}

/// The tube sheet once, as static 3D points (z = 0) in the world view.
fn log_sheet(ctx: &Context, sheet: &TubeSheet) -> Result<()> {
    let centres: Vec<[f32; 3]> = match sheet {
        TubeSheet::Lattice(l) => {
            let mut out = Vec::new();
            for col in l.first_col - 200..l.first_col + 200 {
                for row in l.first_row - 200..l.first_row + 200 {
                    let id = TubeId { row, col };
                    if l.is_usable(id) {
                        let c = l.lattice_centre(id);
                        out.push([c.x as f32, c.y as f32, 0.0]);
                    }
                }
            }
            out
        }
        TubeSheet::Map(m) => m
            .tubes()
            .iter()
            .map(|t| [t.centre_mm.x as f32, t.centre_mm.y as f32, 0.0])
            .collect(),
    };
    ctx.rec.log_static(
        "world/tube_sheet",
        &rerun::Points3D::new(centres)
            .with_radii([3.0f32])
            .with_colors([rerun::Color::from_rgb(90, 90, 110)]),
    )?;
    ctx.rec
        .log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
    Ok(())
}
