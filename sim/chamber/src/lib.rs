//! The simulated water chamber: the stand-in for a plant we do not have.
//!
//! A scenario (`scenario`) is planned into a crawl session (`plan`): every frame's true body,
//! claws, joints and camera, and the gait events. Each frame is ray-cast (`scene`, `render`)
//! through the true camera with OpenCV's real marker bits, and its truth (`truth`) is kept apart:
//! estimating stages get the pixels, the joint encoders and the gait events, never this.
//! Sessions are written as datasets (`dataset`) and cached by scenario, so a session is rendered
//! once per machine.

pub mod dataset;
pub mod marker_views;
pub mod plan;
pub mod render;
pub mod rng;
pub mod scenario;
pub mod scene;
pub mod truth;
pub mod world;

use anyhow::{anyhow, bail, Context as _, Result};
use nalgebra::{Point3, Rotation3, Vector3};
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use plan::Session;
use render::{Frame, Lighting, RayGrid, StaticView};
use scenario::Scenario;
use scene::{Background, Scene, Texture};
use sgloc_geometry::pose::Pose;

/// Bumped whenever a change to the renderer or planner changes what a scenario renders to,
/// so cached sessions of older versions are not reused.
pub const RENDER_VERSION: u32 = 5;

/// The same for the calibration views (cached apart, so a change to them keeps the frames).
pub const CALIBRATION_VERSION: u32 = 6;

/// A planned session ready to render.
pub struct Simulator {
    pub session: Session,
    /// The scenario's text as given (written into datasets).
    pub scenario_text: String,
    /// Every pixel's ray, made at the first render: a session read from the cache (a capture
    /// restarting mid-session) never pays for it (half a second at 2560x1440).
    grid: std::sync::OnceLock<RayGrid>,
    markers: Vec<(u32, Texture)>,
    /// What the camera sees behind the robot and the calibration boards (`render::StaticView`),
    /// from the pose of the last frame that needed one: the frames a pose holds trace only the
    /// tiles their moving objects may cover.
    views: std::sync::Mutex<Views>,
    /// The buffers frames are made in (`render::Scratch`), kept between frames.
    scratch: std::sync::Mutex<render::Scratch>,
}

#[derive(Default)]
struct Views {
    chamber: Option<std::sync::Arc<StaticView>>,
    /// The chamber traced at the last pose that needed it: a pan or tilt resamples it.
    chamber_traced: Option<std::sync::Arc<StaticView>>,
    wall: Option<std::sync::Arc<StaticView>>,
}

/// Most of a frame's tiles a resampled view may leave to trace (the rest of the frame turned
/// out of the traced view's field): past it, the view is traced again at the new pose.
const MOST_MISSING: f64 = 0.2;

impl Simulator {
    /// Plans `text` (a scenario file's contents; `origin` names it in errors).
    pub fn new(text: &str, origin: &str) -> Result<Self> {
        let scenario = Scenario::parse(text, origin)?;
        let session = Session::plan(&scenario).map_err(|e| anyhow!("{origin}: {e}"))?;
        // Checked now (a camera it cannot trace is the scenario's error), built when rendering.
        RayGrid::check(&session.world.camera.model)
            .map_err(|e| anyhow!("{origin}: field `camera`: {e:#}"))?;
        let dictionary = opencv::aruco::get_predefined_dictionary_i32(session.world.dictionary)?;
        let mut markers = Vec::new();
        for m in &session.world.robot.markers {
            markers.push((m.marker_id, marker_cells(&dictionary, m.marker_id)?));
        }
        Ok(Self {
            session,
            scenario_text: text.to_owned(),
            grid: std::sync::OnceLock::new(),
            markers,
            views: Default::default(),
            scratch: Default::default(),
        })
    }

    fn scratch(&self) -> std::sync::MutexGuard<'_, render::Scratch> {
        self.scratch.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn grid(&self) -> Result<&RayGrid> {
        if let Some(grid) = self.grid.get() {
            return Ok(grid);
        }
        let grid = RayGrid::new(&self.session.world.camera.model)?;
        Ok(self.grid.get_or_init(|| grid))
    }

    pub fn load(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read scenario {}", path.display()))?;
        Self::new(&text, &path.display().to_string())
    }

    pub fn scenario(&self) -> &Scenario {
        &self.session.scenario
    }

    pub fn frame_count(&self) -> u32 {
        self.session.frame_count()
    }

    /// A key that changes with anything that changes the render: the parsed scenario (so
    /// comments and formatting do not matter) and the renderer version.
    pub fn cache_key(&self) -> String {
        // A knocked marker's offset turns with its link since version 5 was cut: only the
        // sessions with one render differently, so only their key moves.
        let knocked = self
            .session
            .scenario
            .faults
            .iter()
            .any(|f| matches!(f, scenario::Fault::MarkerShift { .. }));
        let text = format!(
            "{:?}/{RENDER_VERSION}{}",
            self.session.scenario,
            if knocked { "/offset-in-link-axes" } else { "" }
        );
        format!(
            "{}-{:016x}",
            self.session.scenario.name,
            rng::hash(&text.bytes().map(u64::from).collect::<Vec<_>>())
        )
    }

    /// The scene of frame `index`.
    pub fn scene(&self, index: u32) -> Result<Scene> {
        let f = self
            .session
            .frames
            .get(index as usize)
            .ok_or_else(|| anyhow!("frame {index} is past the session's end"))?;
        let texture = |id: u32| {
            self.markers
                .iter()
                .find(|(m, _)| *m == id)
                .map(|(_, t)| t.clone())
                .unwrap_or(Texture::Uniform(0.5))
        };
        Ok(scene::chamber_scene(&self.session, f, &texture))
    }

    fn lighting(&self, camera_position: Point3<f64>) -> Lighting {
        let r = &self.session.scenario.render;
        let o = r.lamp_offset_mm;
        Lighting {
            lamp: camera_position + Vector3::new(o[0], o[1], o[2]),
            ambient: r.ambient,
            reference_mm: 1500.0,
        }
    }

    /// Renders frame `index` and its truth.
    pub fn render(&self, index: u32) -> Result<(Frame, truth::TruthRecord)> {
        let scene = self.scene(index)?;
        let f = &self.session.frames[index as usize];
        let record = truth::truth_record(&self.session, f, &scene);
        let lighting = self.lighting(self.session.world.camera.position_mm);
        let key = rng::hash(&[self.session.scenario.seed, 0xF4A3, index as u64]);
        let (grid, spec, pose) = (
            self.grid()?,
            &self.session.scenario.render,
            &f.camera_from_world,
        );
        let view = self.chamber_view(&scene, pose, &lighting)?;
        let frame = render::render_over(
            &view,
            &scene,
            grid,
            pose,
            spec,
            &lighting,
            key,
            &mut self.scratch(),
        );
        Ok((self.compress(frame)?, record))
    }

    /// The chamber's view from `pose`: the one kept if it fits, else the traced one resampled
    /// for a pan or tilt of the head (it creeps once a cycle), else traced now.
    fn chamber_view(
        &self,
        scene: &Scene,
        pose: &Pose,
        lighting: &Lighting,
    ) -> Result<std::sync::Arc<StaticView>> {
        let (grid, spec) = (self.grid()?, &self.session.scenario.render);
        let mut views = self.views.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(view) = views
            .chamber
            .as_ref()
            .filter(|v| v.fits(scene, grid, pose, spec, lighting))
        {
            return Ok(std::sync::Arc::clone(view));
        }
        let camera = &self.session.world.camera.model;
        let turned = views
            .chamber_traced
            .as_ref()
            .filter(|traced| traced.sees(scene, grid, spec, lighting))
            .and_then(|traced| traced.resampled(camera, grid, pose))
            .filter(|(_, missing)| *missing <= MOST_MISSING);
        let view = std::sync::Arc::new(match turned {
            Some((view, _)) => view,
            None => {
                let traced = std::sync::Arc::new(StaticView::trace(
                    scene,
                    grid,
                    pose,
                    spec,
                    lighting,
                    &mut self.scratch(),
                ));
                views.chamber_traced = Some(std::sync::Arc::clone(&traced));
                views.chamber = Some(std::sync::Arc::clone(&traced));
                return Ok(traced);
            }
        });
        views.chamber = Some(std::sync::Arc::clone(&view));
        Ok(view)
    }

    /// The calibration wall's view (the camera does not move for the boards).
    fn wall_view(
        &self,
        scene: &Scene,
        pose: &Pose,
        lighting: &Lighting,
    ) -> Result<std::sync::Arc<StaticView>> {
        let (grid, spec) = (self.grid()?, &self.session.scenario.render);
        let mut views = self.views.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(view) = views
            .wall
            .as_ref()
            .filter(|v| v.fits(scene, grid, pose, spec, lighting))
        {
            return Ok(std::sync::Arc::clone(view));
        }
        let view = std::sync::Arc::new(StaticView::trace(
            scene,
            grid,
            pose,
            spec,
            lighting,
            &mut self.scratch(),
        ));
        views.wall = Some(std::sync::Arc::clone(&view));
        Ok(view)
    }

    /// Frame `index` with every pixel traced, no static view: what `render` is checked against.
    pub fn render_whole(&self, index: u32) -> Result<Frame> {
        let scene = self.scene(index)?;
        let f = &self.session.frames[index as usize];
        let lighting = self.lighting(self.session.world.camera.position_mm);
        let key = rng::hash(&[self.session.scenario.seed, 0xF4A3, index as u64]);
        let frame = render::render(
            &scene,
            self.grid()?,
            &f.camera_from_world,
            &self.session.scenario.render,
            &lighting,
            key,
        );
        self.compress(frame)
    }

    /// The truth of frame `index` without rendering it.
    pub fn truth(&self, index: u32) -> Result<truth::TruthRecord> {
        let scene = self.scene(index)?;
        Ok(truth::truth_record(
            &self.session,
            &self.session.frames[index as usize],
            &scene,
        ))
    }

    /// Rendered view `k` of the calibration chessboard, seen by the same camera.
    pub fn calibration_view(&self, k: u32) -> Result<Frame> {
        let scene = self.calibration_scene(k)?;
        let identity = Pose {
            rotation: Rotation3::identity(),
            translation: Vector3::zeros(),
        };
        let lighting = self.lighting(Point3::origin());
        let key = rng::hash(&[self.session.scenario.seed, 0xCA1B, k as u64]);
        let (grid, spec) = (self.grid()?, &self.session.scenario.render);
        let view = self.wall_view(&scene, &identity, &lighting)?;
        let frame = render::render_over(
            &view,
            &scene,
            grid,
            &identity,
            spec,
            &lighting,
            key,
            &mut self.scratch(),
        );
        self.compress(frame)
    }

    /// Calibration view `k`'s scene: the chessboard before a grey wall, in the camera's frame.
    fn calibration_scene(&self, k: u32) -> Result<Scene> {
        let spec = &self.session.scenario.calibration;
        let (centre, x, y) = board_pose(&self.session.world.camera.model, spec, k)?;
        let board = scene::chessboard_plate(centre, x, y, spec.inner_corners, spec.square_mm);
        Ok(Scene::new(
            vec![board],
            vec![],
            Background::Wall {
                albedo: 0.3,
                distance_mm: 2500.0,
            },
        ))
    }

    /// Passes a frame through JPEG when the scenario asks for it.
    fn compress(&self, frame: Frame) -> Result<Frame> {
        let quality = self.session.scenario.render.jpeg_quality;
        if quality == 0 {
            return Ok(frame);
        }
        let jpeg = encode(
            &frame,
            ".jpg",
            &[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, quality as i32],
        )?;
        let mat = opencv::imgcodecs::imdecode(
            &Vector::<u8>::from_slice(&jpeg),
            opencv::imgcodecs::IMREAD_GRAYSCALE,
        )?;
        Ok(Frame {
            width: frame.width,
            height: frame.height,
            pixels: mat.data_bytes()?.to_vec(),
        })
    }
}

/// A grey frame as an OpenCV `Mat` (copied).
pub fn to_mat(frame: &Frame) -> Result<Mat> {
    let mat = Mat::new_rows_cols_with_data(frame.height as i32, frame.width as i32, &frame.pixels)?;
    Ok(mat.try_clone()?)
}

/// A frame as binary PGM (P5), the way the render cache keeps frames: a header and the pixels,
/// written and read at memory speed where a PNG's coding cost as much as the render
/// (docs/results.md, "Measurements behind choices in the code").
pub fn encode_pgm(frame: &Frame) -> Vec<u8> {
    let header = format!("P5\n{} {}\n255\n", frame.width, frame.height);
    let mut out = Vec::with_capacity(header.len() + frame.pixels.len());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&frame.pixels);
    out
}

/// A binary PGM of 8-bit pixels (as `encode_pgm` writes it) back into a frame.
pub fn decode_pgm(bytes: &[u8]) -> Result<Frame> {
    // "P5", width, height, maxval, each after white space, then one white-space byte.
    let mut fields = Vec::new();
    let mut at = 0;
    while fields.len() < 4 {
        while at < bytes.len() && bytes[at].is_ascii_whitespace() {
            at += 1;
        }
        let start = at;
        while at < bytes.len() && !bytes[at].is_ascii_whitespace() {
            at += 1;
        }
        if start == at {
            bail!(
                "not a binary PGM: its header ends after {} fields",
                fields.len()
            );
        }
        fields.push(std::str::from_utf8(&bytes[start..at]).unwrap_or(""));
    }
    let number = |k: usize, what: &str| {
        fields[k]
            .parse::<usize>()
            .map_err(|_| anyhow!("not a binary PGM: {what} `{}`", fields[k]))
    };
    if fields[0] != "P5" {
        bail!("not a binary PGM: it starts `{}`, not `P5`", fields[0]);
    }
    let (width, height, maxval) = (
        number(1, "width")?,
        number(2, "height")?,
        number(3, "maximum")?,
    );
    if maxval != 255 {
        bail!("a PGM of maximum {maxval}: only 8-bit (255) frames are read");
    }
    let pixels = bytes.get(at + 1..).unwrap_or(&[]);
    if pixels.len() != width * height {
        bail!(
            "a {width}x{height} PGM with {} bytes of pixels, not {}",
            pixels.len(),
            width * height
        );
    }
    Ok(Frame {
        width,
        height,
        pixels: pixels.to_vec(),
    })
}

/// Encodes a frame as a lossless PNG, the way datasets keep frames: Huffman coding only, as
/// the sensor noise leaves LZ77 nothing to find (at 3840x2160: 4.3 MB in 0.19 s, against
/// OpenCV's default level 3, 4.9 MB in 0.38 s).
pub fn encode_png(frame: &Frame) -> Result<Vec<u8>> {
    use opencv::imgcodecs::{
        IMWRITE_PNG_COMPRESSION, IMWRITE_PNG_STRATEGY, IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
    };
    encode(
        frame,
        ".png",
        &[
            IMWRITE_PNG_COMPRESSION,
            1,
            IMWRITE_PNG_STRATEGY,
            IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
        ],
    )
}

/// Encodes a frame (".png" or ".jpg") with OpenCV.
pub fn encode(frame: &Frame, ext: &str, params: &[i32]) -> Result<Vec<u8>> {
    let mat = Mat::new_rows_cols_with_data(frame.height as i32, frame.width as i32, &frame.pixels)?;
    let mut out = Vector::<u8>::new();
    opencv::imgcodecs::imencode(ext, &mat, &mut out, &Vector::from_slice(params))?;
    Ok(out.to_vec())
}

/// A marker's cells from OpenCV's own dictionary (so the detector decodes what we draw).
pub fn marker_cells(
    dictionary: &opencv::core::Ptr<opencv::aruco::Dictionary>,
    id: u32,
) -> Result<Texture> {
    use opencv::aruco::DictionaryTraitConst;
    let bits = dictionary.marker_size() as usize;
    let side = bits + 2;
    let mut image = Mat::default();
    opencv::aruco::draw_marker(dictionary, id as i32, side as i32, &mut image, 1)
        .with_context(|| format!("marker id {id} is not in the dictionary"))?;
    let bytes = image.data_bytes()?;
    if bytes.len() != side * side {
        bail!(
            "OpenCV drew marker {id} as {} pixels, not {side}x{side}",
            bytes.len()
        );
    }
    Ok(scene::marker_texture(
        &bytes.iter().map(|&b| b > 127).collect::<Vec<_>>(),
        side,
    ))
}

/// Pose of calibration view `k` in the camera frame: the board's centre and axes. Views sweep
/// the image (its corners, where distortion shows most) at several distances and tilts.
fn board_pose(
    camera: &sgloc_geometry::CameraModel,
    spec: &scenario::CalibrationSpec,
    k: u32,
) -> Result<(Point3<f64>, Vector3<f64>, Vector3<f64>)> {
    const SPOTS: [(f64, f64); 9] = [
        (0.0, 0.0),
        (-1.0, -1.0),
        (1.0, -1.0),
        (1.0, 1.0),
        (-1.0, 1.0),
        (0.0, -1.0),
        (0.0, 1.0),
        (-1.0, 0.0),
        (1.0, 0.0),
    ];
    let (sx, sy) = SPOTS[k as usize % SPOTS.len()];
    let round = k as usize / SPOTS.len();
    let t = (k as f64 * 0.618_034).fract();
    let distance = spec.distance_mm[0] + (spec.distance_mm[1] - spec.distance_mm[0]) * t;
    // Tilted by up to 35 degrees: foreshortening is what separates the focal length from the
    // board's distance (boards tilted 20 degrees at most left a wide lens's fx 0.2-2 % off).
    let tilt_x = [0.6, -0.5, 0.35][(k as usize + round) % 3] * if sy > 0.0 { -1.0 } else { 1.0 };
    let tilt_y =
        [-0.5, 0.6, 0.25][(k as usize + 2 * round) % 3] * if sx > 0.0 { -1.0 } else { 1.0 };
    let roll = [0.0, 0.15, -0.1, 0.3][k as usize % 4];
    // Towards the image's corners the wide lens already shrinks the board: tilt it less, so
    // OpenCV's search still finds it.
    let gentle = if sx != 0.0 && sy != 0.0 { 0.5 } else { 1.0 };
    let (tilt_x, tilt_y) = (tilt_x * gentle, tilt_y * gentle);
    let tilt = Rotation3::from_axis_angle(&Vector3::x_axis(), tilt_x)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), tilt_y)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
    let half = [
        (spec.inner_corners[0] + 3) as f64 * spec.square_mm / 2.0,
        (spec.inner_corners[1] + 3) as f64 * spec.square_mm / 2.0,
    ];
    let (w, h) = (camera.width_px as f64, camera.height_px as f64);
    // From the image's corner or edge, pull the board towards the centre until all of it is in
    // the image: the views reach the image's corners, where a wide lens's distortion is
    // strongest and a model fitted short of them extrapolates.
    for shrink in 0..50 {
        let scale = 1.0 - 0.02 * shrink as f64;
        let px = nalgebra::Point2::new(
            w / 2.0 + sx * scale * w / 2.0,
            h / 2.0 + sy * scale * h / 2.0,
        );
        let ray = camera.back_project(&px)?;
        let centre = Point3::from(ray * (distance / ray.z));
        // Held as an operator holds it: facing the camera along its line of sight, then
        // tilted (facing the optical axis instead, a wide lens's edge sees it edge-on).
        let facing =
            Rotation3::rotation_between(&Vector3::z(), &ray).unwrap_or_else(Rotation3::identity);
        let rotation = facing * tilt;
        // Board x along the image's x, y towards the image's top, facing the camera.
        let (x, y) = (rotation * Vector3::x(), rotation * -Vector3::y());
        let fits = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .iter()
            .all(|(a, b)| {
                let corner = centre + x * (a * half[0]) + y * (b * half[1]);
                camera
                    .project(&corner.coords)
                    .is_ok_and(|p| p.x > 8.0 && p.y > 8.0 && p.x < w - 9.0 && p.y < h - 9.0)
            });
        if fits {
            return Ok((centre, x, y));
        }
    }
    bail!("calibration view {k}: the chessboard does not fit in the image at {distance:.0} mm")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cache's PGM and the datasets' PNG (Huffman coding only) give back the rendered
    /// pixels exactly, read by OpenCV and by `decode_pgm`; a damaged PGM is refused.
    #[test]
    fn the_cached_pgm_and_the_png_are_lossless() {
        let (frame, _) = small("", "").render(0).unwrap();
        for bytes in [encode_png(&frame).unwrap(), encode_pgm(&frame)] {
            let decoded = opencv::imgcodecs::imdecode(
                &Vector::<u8>::from_slice(&bytes),
                opencv::imgcodecs::IMREAD_UNCHANGED,
            )
            .unwrap();
            assert_eq!((decoded.cols(), decoded.rows()), (640, 360));
            assert_eq!(decoded.data_bytes().unwrap(), &frame.pixels[..]);
        }
        let pgm = encode_pgm(&frame);
        assert_eq!(decode_pgm(&pgm).unwrap().pixels, frame.pixels);
        let cut = decode_pgm(&pgm[..pgm.len() - 1])
            .err()
            .expect("a cut PGM refused")
            .to_string();
        assert!(cut.contains("640x360 PGM with 230399 bytes"), "{cut}");
        assert!(decode_pgm(b"P2\n2 2\n255\n")
            .err()
            .expect("a text PGM refused")
            .to_string()
            .contains("`P2`"));
    }

    /// A camera turned about its axis sees the same scene turned: each marker's corners, about
    /// the principal point, are the unturned camera's rotated by the roll (the normalised
    /// image; the distortion is radial and tangential terms are tiny).
    #[test]
    fn a_rolled_camera_sees_the_scene_turned() {
        let plain = small("distortion = [0.0, 0.0, 0.0, 0.0, 0.0]", "");
        let rolled = small(
            "distortion = [0.0, 0.0, 0.0, 0.0, 0.0]\nroll_deg = 30.0",
            "",
        );
        let model = &plain.session.world.camera.model;
        let (a, b) = (plain.truth(0).unwrap(), rolled.truth(0).unwrap());
        let (sin, cos) = 30f64.to_radians().sin_cos();
        for (ma, mb) in a.markers.iter().zip(&b.markers) {
            for (pa, pb) in ma.corners_px.iter().zip(&mb.corners_px) {
                let (x, y) = (pa[0] - model.cx, pa[1] - model.cy);
                // The camera turned by +30° about its axis: the scene turns by -30° in the image.
                let expected = [model.cx + x * cos + y * sin, model.cy - x * sin + y * cos];
                assert!(
                    (expected[0] - pb[0]).hypot(expected[1] - pb[1]) < 1e-6,
                    "marker {}: {expected:?} vs {pb:?}",
                    ma.id
                );
            }
        }
    }

    /// A short session at 640x360: install and two crawl cycles, `extra` added.
    fn small(camera: &str, extra: &str) -> Simulator {
        let text = format!(
            "name = \"static-view\"\n[camera]\nwidth_px = 640\nheight_px = 360\n{camera}\n[[path]]\ncols = 2\ncycles = 2\n{extra}"
        );
        Simulator::new(&text, "static-view test").unwrap()
    }

    /// Frames over the chamber's static view are the frames traced whole, to the last bit, at
    /// the pose the view was traced from, a hose hanging over a marker or not; calibration views
    /// too. With the head creeping from cycle to cycle (a resampled view), the markers' pixels
    /// are still the same to the bit and the background within the noise on average.
    #[test]
    fn frames_over_static_views_are_the_frames_traced_whole() {
        let still = small(
            "pan_tilt_creep_deg_per_cycle = [0.0, 0.0]\npan_tilt_repeatability_deg = 0.0",
            "",
        );
        check_frames(
            &still,
            &[0, 1, still.frame_count() / 2, still.frame_count() - 1],
        );
        let cable = small(
            "pan_tilt_creep_deg_per_cycle = [0.0, 0.0]\npan_tilt_repeatability_deg = 0.0",
            "[[faults]]\nkind = \"cable\"\nclaws = [1, 3]\ncycles = [1, 2]\n",
        );
        let with_hoses: Vec<u32> = (0..cable.frame_count())
            .filter(|&i| !cable.scene(i).unwrap().capsules.is_empty())
            .collect();
        assert!(!with_hoses.is_empty(), "no frame shows a hose");
        check_frames(
            &cable,
            &[
                0,
                with_hoses[0],
                with_hoses[with_hoses.len() / 2],
                cable.frame_count() - 1,
            ],
        );

        let creeping = small("pan_tilt_creep_deg_per_cycle = [0.05, -0.08]", "");
        let last = creeping.frame_count() - 1;
        let poses: Vec<Pose> = (0..=last)
            .map(|i| creeping.session.frames[i as usize].camera_from_world)
            .collect();
        assert!(
            poses.iter().any(|p| *p != poses[0]),
            "the head did not move"
        );
        for index in [0, last / 2, last] {
            let (over, truth) = creeping.render(index).unwrap();
            let whole = creeping.render_whole(index).unwrap();
            let diffs: Vec<u8> = over
                .pixels
                .iter()
                .zip(&whole.pixels)
                .map(|(a, b)| a.abs_diff(*b))
                .collect();
            let mean = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / diffs.len() as f64;
            // A lookup between traced pixels softens the bores' edges (at 640x360 a bore is six
            // pixels across): about the noise's own spread, on average.
            assert!(
                mean < 4.0,
                "frame {index}: background {mean:.2} grey levels off on average"
            );
            for marker in truth.markers.iter().filter(|m| m.visible) {
                // The pixels inside the marker's black square: the quiet zone around it keeps
                // the background's lookup (and its blur) off them.
                let quad = &marker.corners_px;
                let inside = |x: f64, y: f64| {
                    let side = |k: usize| {
                        let (a, b) = (quad[k], quad[(k + 1) % 4]);
                        (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
                    };
                    let s: Vec<f64> = (0..4).map(side).collect();
                    s.iter().all(|v| *v > 0.0) || s.iter().all(|v| *v < 0.0)
                };
                let (xs, ys): (Vec<f64>, Vec<f64>) = quad.iter().map(|c| (c[0], c[1])).unzip();
                let range = |v: &[f64]| {
                    (
                        v.iter().cloned().fold(f64::INFINITY, f64::min) as usize,
                        v.iter().cloned().fold(0.0, f64::max) as usize + 1,
                    )
                };
                let ((x0, x1), (y0, y1)) = (range(&xs), range(&ys));
                let mut compared = 0;
                for y in y0..=y1.min(over.height - 1) {
                    for x in (x0..=x1.min(over.width - 1)).filter(|&x| inside(x as f64, y as f64)) {
                        let k = y * over.width + x;
                        assert_eq!(
                            over.pixels[k], whole.pixels[k],
                            "frame {index}, marker {}, pixel ({x}, {y})",
                            marker.id
                        );
                        compared += 1;
                    }
                }
                assert!(
                    compared > 20,
                    "frame {index}, marker {}: {compared} pixels inside",
                    marker.id
                );
            }
        }
    }

    fn check_frames(sim: &Simulator, frames: &[u32]) {
        for &index in frames {
            let (frame, _) = sim.render(index).unwrap();
            assert!(
                frame.pixels == sim.render_whole(index).unwrap().pixels,
                "frame {index} differs"
            );
        }
        assert!(
            sim.views.lock().unwrap().chamber.is_some(),
            "a static view served the frames"
        );
        for k in [0, 1] {
            let view = sim.calibration_view(k).unwrap();
            let identity = Pose {
                rotation: Rotation3::identity(),
                translation: Vector3::zeros(),
            };
            let key = rng::hash(&[sim.session.scenario.seed, 0xCA1B, k as u64]);
            let scene = sim.calibration_scene(k).unwrap();
            let scene_frame = render::render(
                &scene,
                sim.grid().unwrap(),
                &identity,
                &sim.session.scenario.render,
                &sim.lighting(Point3::origin()),
                key,
            );
            assert!(
                view.pixels == sim.compress(scene_frame).unwrap().pixels,
                "calibration view {k} differs"
            );
        }
    }
}
