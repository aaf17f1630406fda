//! Chessboard tools: Zhang intrinsic calibration (OpenCV's `calibrateCamera`, as the paper and
//! OpenCV's `samples/cpp/calibration.cpp` do it) and per-image extrinsics with sgloc's own
//! solver. Corner detection follows OpenCV's calibration sample exactly, so the results can be
//! compared with its published output.

use anyhow::{anyhow, bail, Context as _, Result};
use nalgebra::{Point2, Point3, Vector3};
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use sgloc_geometry::camera::{CameraModel, Distortion, LensModel};
use sgloc_geometry::pose::{solve_pnp, PnpOptions, PoseSolution};
use sgloc_geometry::Pose;
use std::path::{Path, PathBuf};

/// Inner-corner grid of a board, "COLSxROWS".
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Board {
    pub cols: i32,
    pub rows: i32,
}

impl std::str::FromStr for Board {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (c, r) = s
            .split_once(['x', 'X'])
            .ok_or_else(|| format!("`{s}`: use COLSxROWS, e.g. 9x6"))?;
        let parse = |v: &str| v.trim().parse::<i32>().ok().filter(|&n| n >= 2);
        match (parse(c), parse(r)) {
            (Some(cols), Some(rows)) => Ok(Board { cols, rows }),
            _ => Err(format!("`{s}`: both counts must be whole numbers >= 2")),
        }
    }
}

impl Board {
    /// Corner positions on the board (z = 0), x fastest, as OpenCV's sample orders them.
    pub fn object_points(&self, square: f64) -> Vec<Point3<f64>> {
        (0..self.rows)
            .flat_map(|y| {
                (0..self.cols).map(move |x| Point3::new(x as f64 * square, y as f64 * square, 0.0))
            })
            .collect()
    }
}

/// One image's detected corners.
pub struct View {
    pub path: PathBuf,
    pub size: Size,
    pub corners: Vector<Point2f>,
}

/// An image as greyscale; errors name the file.
fn read_gray(path: &Path) -> Result<Mat> {
    let gray = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)
        .with_context(|| format!("cannot read {}", path.display()))?;
    if gray.empty() {
        bail!("{} is not a readable image", path.display());
    }
    Ok(gray)
}

/// Images wider than this are searched for the board at this width, and the corners refined
/// at full resolution, so the result keeps full-resolution accuracy. OpenCV's search time grows
/// steeply with the image (3 s at 1280 px, minutes for a 2560x1440 view).
const SEARCH_WIDTH_PX: i32 = 960;

/// Finds the board. Images up to [`SEARCH_WIDTH_PX`] wide (OpenCV's own sets) follow OpenCV's
/// calibration-sample recipe exactly: `findChessboardCorners` with ADAPTIVE_THRESH |
/// FAST_CHECK | NORMALIZE_IMAGE, then `cornerSubPix` (11x11, 30 iterations or 0.1 px). Larger
/// images are searched at that width by the sector-based detector (`findChessboardCornersSB`)
/// first: on rendered views of wide lenses the sample's search missed small or washed-out
/// boards and spent up to a minute a view failing (SB: under 0.1 s, and found them), then by
/// the sample's search; `cornerSubPix` at full resolution either way (its window narrowed to the board's squares). `Ok(None)` when the
/// board is not in the image.
pub fn detect(path: &Path, board: Board) -> Result<Option<View>> {
    let gray = read_gray(path)?;
    let pattern = Size::new(board.cols, board.rows);
    let mut corners = Vector::<Point2f>::new();
    let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH
        | calib3d::CALIB_CB_FAST_CHECK
        | calib3d::CALIB_CB_NORMALIZE_IMAGE;
    if gray.cols() > SEARCH_WIDTH_PX {
        let scale = SEARCH_WIDTH_PX as f64 / gray.cols() as f64;
        let mut small = Mat::default();
        imgproc::resize(
            &gray,
            &mut small,
            Size::default(),
            scale,
            scale,
            imgproc::INTER_AREA,
        )?;
        // Flags 0: NORMALIZE_IMAGE lost most of these boards to SB.
        if !calib3d::find_chessboard_corners_sb(&small, pattern, &mut corners, 0)?
            && !calib3d::find_chessboard_corners(&small, pattern, &mut corners, flags)?
        {
            return Ok(None);
        }
        // Pixel centres map as (x + 0.5) / scale - 0.5.
        let scaled: Vec<Point2f> = corners
            .iter()
            .map(|c| {
                Point2f::new(
                    ((c.x as f64 + 0.5) / scale - 0.5) as f32,
                    ((c.y as f64 + 0.5) / scale - 0.5) as f32,
                )
            })
            .collect();
        corners = Vector::from_slice(&scaled);
    } else if !calib3d::find_chessboard_corners(&gray, pattern, &mut corners, flags)? {
        return Ok(None);
    }
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_EPS + opencv::core::TermCriteria_COUNT,
        30,
        0.1,
    )?;
    let half = if gray.cols() > SEARCH_WIDTH_PX {
        sub_pixel_half_window(&corners, board)
    } else {
        11
    };
    imgproc::corner_sub_pix(
        &gray,
        &mut corners,
        Size::new(half, half),
        Size::new(-1, -1),
        criteria,
    )?;
    Ok(Some(View {
        path: path.to_path_buf(),
        size: gray.size()?,
        corners,
    }))
}

/// `cornerSubPix`'s half window beyond OpenCV's own sets' size (which keep the sample's 11 px):
/// 11 px, narrowed where the board's squares are small in the image (a wide lens's views, foreshortened in its corners) so the window never
/// reaches the next corner, whose edges would pull the corner off by pixels.
fn sub_pixel_half_window(corners: &Vector<Point2f>, board: Board) -> i32 {
    let at = |c: i32, r: i32| corners.get((r * board.cols + c) as usize).ok();
    let mut closest = f32::INFINITY;
    for r in 0..board.rows {
        for c in 0..board.cols {
            let Some(p) = at(c, r) else { continue };
            for q in [at(c + 1, r).filter(|_| c + 1 < board.cols), at(c, r + 1)]
                .into_iter()
                .flatten()
            {
                closest = closest.min((p.x - q.x).hypot(p.y - q.y));
            }
        }
    }
    // The window reaches `half` px each way: short of the nearest next corner (past it are
    // that corner's other edges, which do not pass through this one).
    ((closest / 2.0).ceil() as i32 - 1).clamp(3, 11)
}

/// Corners detected elsewhere (another detector, or a reference run), by image file name:
/// JSON `{"views": [{"image": NAME, "corners": [[x, y], ...]}]}`.
pub struct CornerFile {
    path: PathBuf,
    views: std::collections::HashMap<String, Vector<Point2f>>,
}

impl CornerFile {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let json: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
        let mut views = std::collections::HashMap::new();
        let list = json["views"]
            .as_array()
            .ok_or_else(|| anyhow!("{}: field `views` must be a list", path.display()))?;
        for (i, v) in list.iter().enumerate() {
            let err = |what: &str| anyhow!("{}: views[{i}]: {what}", path.display());
            let name = v["image"]
                .as_str()
                .ok_or_else(|| err("field `image` must be a file name"))?;
            let corners = v["corners"]
                .as_array()
                .ok_or_else(|| err("field `corners` must be a list of [x, y]"))?;
            let corners = corners
                .iter()
                .map(|c| match (c[0].as_f64(), c[1].as_f64()) {
                    (Some(x), Some(y)) => Ok(Point2f::new(x as f32, y as f32)),
                    _ => Err(err("a corner is not [x, y]")),
                })
                .collect::<Result<Vector<Point2f>>>()?;
            views.insert(name.to_owned(), corners);
        }
        Ok(Self {
            path: path.to_path_buf(),
            views,
        })
    }

    fn view(&self, image: &Path, board: Board) -> Result<View> {
        let name = image
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let corners = self
            .views
            .get(&name)
            .ok_or_else(|| anyhow!("{}: no corners for image {name}", self.path.display()))?;
        if corners.len() != (board.cols * board.rows) as usize {
            bail!(
                "{}: image {name} has {} corners, the {}x{} board {}",
                self.path.display(),
                corners.len(),
                board.cols,
                board.rows,
                board.cols * board.rows
            );
        }
        let size = read_gray(image)?.size()?;
        Ok(View {
            path: image.to_path_buf(),
            size,
            corners: corners.clone(),
        })
    }
}

/// Each image's corners, detected or from a corner file; images without the board come back
/// in the second list.
pub fn views(
    images: &[PathBuf],
    board: Board,
    corners: Option<&CornerFile>,
) -> Result<(Vec<View>, Vec<PathBuf>)> {
    // OpenCV's board search runs on one core and takes seconds a large view: the views are
    // searched on every core, each image's result kept in its place.
    let searched: Vec<Result<Option<View>>> = match corners {
        Some(file) => images
            .iter()
            .map(|path| file.view(path, board).map(Some))
            .collect(),
        None => {
            let threads = std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .min(images.len().max(1));
            let next = std::sync::atomic::AtomicUsize::new(0);
            let slots: Vec<std::sync::Mutex<Option<Result<Option<View>>>>> =
                images.iter().map(|_| std::sync::Mutex::new(None)).collect();
            std::thread::scope(|scope| {
                for _ in 0..threads {
                    scope.spawn(|| loop {
                        let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(path) = images.get(k) else { break };
                        *slots[k].lock().unwrap_or_else(|e| e.into_inner()) =
                            Some(detect(path, board));
                    });
                }
            });
            slots
                .into_iter()
                .map(|s| {
                    s.into_inner()
                        .unwrap_or_else(|e| e.into_inner())
                        .expect("every view searched")
                })
                .collect()
        }
    };
    let mut found = Vec::new();
    let mut rejected = Vec::new();
    for (path, view) in images.iter().zip(searched) {
        match view? {
            Some(view) => found.push(view),
            None => rejected.push(path.clone()),
        }
    }
    Ok((found, rejected))
}

pub fn pixels(view: &View) -> Vec<Point2<f64>> {
    view.corners
        .iter()
        .map(|p| Point2::new(f64::from(p.x), f64::from(p.y)))
        .collect()
}

/// `sgloc pose`: one line per image: name, rvec, tvec, RMS reprojection error.
pub fn pose(
    camera_file: &Path,
    board: Board,
    square: f64,
    images: &[PathBuf],
    corners: Option<&CornerFile>,
) -> Result<Vec<(PathBuf, PoseSolution)>> {
    let camera = CameraModel::load(camera_file).map_err(|e| anyhow!("{e}"))?;
    let object = board.object_points(square);
    let (views, rejected) = views(images, board, corners)?;
    if let Some(path) = rejected.first() {
        bail!(
            "{}: chessboard {}x{} not found",
            path.display(),
            board.cols,
            board.rows
        );
    }
    views
        .iter()
        .map(|view| {
            let solution = solve_pnp(&camera, &object, &pixels(view), &PnpOptions::default())
                .map_err(|e| anyhow!("{}: {e}", view.path.display()))?;
            Ok((view.path.clone(), solution))
        })
        .collect()
}

pub fn format_pose_line(path: &Path, s: &PoseSolution) -> String {
    let r = s.camera_from_world.rvec();
    let t = s.camera_from_world.translation;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!(
        "{name} rvec {:.12e} {:.12e} {:.12e} tvec {:.12e} {:.12e} {:.12e} rms_px {:.12e}",
        r.x, r.y, r.z, t.x, t.y, t.z, s.report.rms_block_norm
    )
}

/// The largest reprojection error a calibration is given out with, px (OpenCV's own left
/// set, found by its sample, fits to 0.39 px; the simulator's views to 0.06–0.25 px).
const MAX_REPROJECTION_ERROR_PX: f64 = 1.0;

/// Pinhole models within this of the best one's held-out error are as good: the simplest of
/// them is chosen (a richer model fits the views as well and bends where they did not reach).
const MODEL_MARGIN: f64 = 0.02;

/// Held-out views need this many views in all (5 folds of at least one, trained on 5 or more).
const MIN_VIEWS_TO_CHOOSE: usize = 6;

/// One lens model tried on the views.
#[derive(Debug, Clone)]
pub struct ModelTrial {
    pub model: LensModel,
    /// RMS reprojection error of the views each left out of its fold's calibration, each posed
    /// by sgloc's own PnP with the fold's camera, px; `None` with too few views to hold out.
    pub held_out_px: Option<f64>,
    /// RMS reprojection error of the calibration on all views, px.
    pub fit_px: f64,
}

/// Result of `calibrate-intrinsics`.
pub struct Calibration {
    pub camera: CameraModel,
    /// sqrt(Σ‖proj − img‖² / N) over all corners of the used views (OpenCV's sample's figure).
    pub avg_reprojection_error_px: f64,
    pub per_view_px: Vec<(PathBuf, f64)>,
    /// Images in which the board was not found.
    pub rejected: Vec<PathBuf>,
    pub extrinsics: Vec<[f64; 6]>,
    /// Every model tried (the chosen one's is `camera.distortion.model()`), or failed and why.
    pub trials: Vec<Result<ModelTrial, (LensModel, String)>>,
}

/// A camera solved by OpenCV on some of the views, with each view's pose.
#[derive(Clone)]
struct Solved {
    camera: CameraModel,
    camera_from_board: Vec<Pose>,
    /// OpenCV's reprojection error of the solve, what the solves from several starts compare.
    rms_px: f64,
}

/// The lowest error of `solves`, the first of equals.
fn lowest(solves: impl IntoIterator<Item = Solved>) -> Option<Solved> {
    solves
        .into_iter()
        .fold(None, |best: Option<Solved>, s| match best {
            Some(b) if b.rms_px <= s.rms_px => Some(b),
            _ => Some(s),
        })
}

/// A model's solve from OpenCV's own start (the identity's K; for the standard model beyond
/// [`SEARCH_WIDTH_PX`] also with k3 held, then freed): computed, or the answer of an earlier
/// solve on the same views, which it would repeat.
enum FromIdentity<'a> {
    Solve,
    Known(Option<&'a Solved>),
}

/// A solve's lowest-error answer, and its answer from the identity (`None` where every such
/// solve failed: the fisheye's may).
struct Solves {
    best: Solved,
    from_identity: Option<Solved>,
}

impl Solved {
    /// Each view's squared reprojection errors summed, by sgloc's projection of the model.
    fn view_errors(&self, object: &[Point3<f64>], views: &[&View]) -> Vec<f64> {
        views
            .iter()
            .zip(&self.camera_from_board)
            .map(|(v, pose)| squared_errors(&self.camera, pose, object, v))
            .collect()
    }
}

fn squared_errors(
    camera: &CameraModel,
    camera_from_board: &Pose,
    object: &[Point3<f64>],
    view: &View,
) -> f64 {
    object
        .iter()
        .zip(view.corners.iter())
        .map(
            |(p, q)| match camera.project(&camera_from_board.transform(p)) {
                Ok(px) => (px.x - f64::from(q.x)).powi(2) + (px.y - f64::from(q.y)).powi(2),
                Err(_) => f64::INFINITY,
            },
        )
        .sum()
}

/// The solves stop when a step changes the parameters by less than this, relative: converged
/// to far below what the corners resolve. (At `f64::EPSILON` no step is ever that small and
/// every solve ran out its iterations, for the same answer.)
const CONVERGED: f64 = 1e-12;

/// OpenCV's calibration of `model` on `views`: K from the identity, as in OpenCV's sample, and
/// from each of `starts` (a simpler model's answer, or this model's on some of the views), the
/// lowest error kept.
fn solve(
    model: LensModel,
    views: &[&View],
    object: &[Point3<f64>],
    fix_aspect_ratio: bool,
    identity: FromIdentity,
    starts: &[&Solved],
) -> Result<Solves> {
    let from_identity = matches!(identity, FromIdentity::Solve);
    let size = views[0].size;
    let object_f: Vector<Point3f> = object
        .iter()
        .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
        .collect();
    let mut object_points = Vector::<Vector<Point3f>>::new();
    let mut image_points = Vector::<Vector<Point2f>>::new();
    for v in views {
        object_points.push(object_f.clone());
        image_points.push(v.corners.clone());
    }
    let aspect = if fix_aspect_ratio {
        calib3d::CALIB_FIX_ASPECT_RATIO
    } else {
        0
    };
    // The sample's 30 iterations on OpenCV's own sets' size; beyond it a wide lens's solve can
    // be far from its minimum at 30 (docs/results.md, "Lens calibration") and is there at 300.
    let iterations = if size.width > SEARCH_WIDTH_PX {
        300
    } else {
        30
    };
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        iterations,
        CONVERGED,
    )?;
    type Answer = (f64, Mat, Mat, Vector<Mat>, Vector<Mat>);
    let pinhole = |flags: i32, start: Option<(&Mat, &Mat)>| -> Result<Answer> {
        let (mut k, mut dist) = match start {
            Some((k, dist)) => (k.try_clone()?, dist.try_clone()?),
            None => (
                Mat::eye(3, 3, opencv::core::CV_64F)?.to_mat()?,
                Mat::default(),
            ),
        };
        let (mut rvecs, mut tvecs) = (Vector::<Mat>::new(), Vector::<Mat>::new());
        let guess = if start.is_some() {
            calib3d::CALIB_USE_INTRINSIC_GUESS
        } else {
            0
        };
        let rms = calib3d::calibrate_camera(
            &object_points,
            &image_points,
            size,
            &mut k,
            &mut dist,
            &mut rvecs,
            &mut tvecs,
            flags | guess | aspect,
            criteria,
        )?;
        Ok((rms, k, dist, rvecs, tvecs))
    };
    // A pinhole answer as a start: its K, and its coefficients padded with zeros.
    let start_from = |s: &Solved, n: usize| -> Result<(Mat, Mat)> {
        let k = Mat::from_slice_2d(&[
            [s.camera.fx, s.camera.skew, s.camera.cx],
            [0.0, s.camera.fy, s.camera.cy],
            [0.0, 0.0, 1.0],
        ])?;
        let mut d = s.camera.distortion.to_vec();
        d.resize(n, 0.0);
        Ok((k, Mat::from_slice(&d)?.try_clone()?))
    };
    // The candidate solves are independent (a start each, the identity's besides): each on its
    // own thread, the lowest error kept in the order they are listed, as one thread would.
    type Candidate<'a> = Box<dyn FnOnce() -> Result<Answer> + Send + 'a>;
    // Each candidate, and whether it is a solve from the identity.
    let mut candidates: Vec<(bool, Candidate)> = Vec::new();
    match model {
        LensModel::Standard => {
            if from_identity {
                candidates.push((true, Box::new(|| pinhole(0, None))));
            }
            for s in starts {
                let (k, d) = start_from(s, 5)?;
                candidates.push((false, Box::new(move || pinhole(0, Some((&k, &d))))));
            }
            // Beyond OpenCV's own sets' size (the sample's recipe, kept exactly up to that
            // width), a wide lens can leave the sample's solve in a false minimum (every view
            // several pixels off, k2 and k3 in the tens): solved again with k3 held at 0, and
            // from there with k3 free, the lowest error kept.
            if from_identity && size.width > SEARCH_WIDTH_PX {
                candidates.push((
                    true,
                    Box::new(|| {
                        let held = pinhole(calib3d::CALIB_FIX_K3, None)?;
                        let freed = pinhole(0, Some((&held.1, &held.2)))?;
                        Ok(if freed.0 < held.0 { freed } else { held })
                    }),
                ));
            }
        }
        LensModel::Rational | LensModel::ThinPrism => {
            let flags = calib3d::CALIB_RATIONAL_MODEL
                | if model == LensModel::ThinPrism {
                    calib3d::CALIB_THIN_PRISM_MODEL
                } else {
                    0
                };
            if from_identity {
                candidates.push((true, Box::new(move || pinhole(flags, None))));
            }
            for s in starts {
                let (k, d) = start_from(s, model.coefficients())?;
                candidates.push((false, Box::new(move || pinhole(flags, Some((&k, &d))))));
            }
        }
        LensModel::Fisheye => {
            // cv::fisheye has no fixed aspect ratio; its skew is held at 0 as the pinhole's is.
            // It starts from the standard model's K with no distortion: its own start fails or
            // stalls on views in a wide lens's corners (docs/results.md).
            let fisheye = |start: Option<(Mat, Mat, i32)>| -> Result<Answer> {
                let (mut k, mut d, guess) = match start {
                    Some(start) => start,
                    None => (
                        Mat::eye(3, 3, opencv::core::CV_64F)?.to_mat()?,
                        Mat::zeros(4, 1, opencv::core::CV_64F)?.to_mat()?,
                        0,
                    ),
                };
                let (mut rvecs, mut tvecs) = (Vector::<Mat>::new(), Vector::<Mat>::new());
                let flags = calib3d::Fisheye_CALIB_RECOMPUTE_EXTRINSIC
                    | calib3d::Fisheye_CALIB_FIX_SKEW
                    | guess;
                let criteria = TermCriteria::new(
                    opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
                    100,
                    CONVERGED,
                )?;
                let rms = calib3d::calibrate(
                    &object_points,
                    &image_points,
                    size,
                    &mut k,
                    &mut d,
                    &mut rvecs,
                    &mut tvecs,
                    flags,
                    criteria,
                )?;
                Ok((rms, k, d, rvecs, tvecs))
            };
            if from_identity {
                candidates.push((true, Box::new(move || fisheye(None))));
            }
            for s in starts {
                // A fisheye's answer with its coefficients; a pinhole's K alone.
                let (k, d) = start_from(s, 4)?;
                let d = if s.camera.distortion.model() == LensModel::Fisheye {
                    d
                } else {
                    Mat::zeros(4, 1, opencv::core::CV_64F)?.to_mat()?
                };
                let start = (k, d, calib3d::Fisheye_CALIB_USE_INTRINSIC_GUESS);
                candidates.push((false, Box::new(move || fisheye(Some(start)))));
            }
        }
    }
    let (identities, jobs): (Vec<bool>, Vec<Candidate>) = candidates.into_iter().unzip();
    let answers = identities
        .into_iter()
        .zip(each_on_its_thread(jobs, "a calibration solve"));
    // A pinhole solve that fails fails the model, as OpenCV's own call would; the fisheye's
    // solves fail on some starts (`InitExtrinsics`), so any that succeeds will do; a solve
    // that diverged is not an answer.
    let (mut from_identity_solves, mut from_starts, mut first_error) =
        (Vec::new(), Vec::new(), None);
    for (identity, answer) in answers {
        match answer.and_then(|a| solved_from(model, size, views.len(), a)) {
            Ok(Some(solved)) if identity => from_identity_solves.push(solved),
            Ok(Some(solved)) => from_starts.push(solved),
            Ok(None) => {
                first_error.get_or_insert(anyhow!("the {} model's solve diverged", model.name()));
            }
            Err(e) if model == LensModel::Fisheye => {
                first_error.get_or_insert(e);
            }
            Err(e) => return Err(e),
        }
    }
    let from_identity = match identity {
        FromIdentity::Solve => lowest(from_identity_solves),
        FromIdentity::Known(known) => known.cloned(),
    };
    match lowest(from_identity.iter().cloned().chain(from_starts)) {
        Some(best) => Ok(Solves {
            best,
            from_identity,
        }),
        None => Err(first_error
            .unwrap_or_else(|| anyhow!("the {} model had no solve to start from", model.name()))),
    }
}

/// Each of `jobs` on its own thread, the answers in the jobs' order (`what` names a job that
/// panicked).
fn each_on_its_thread<T: Send, F: FnOnce() -> Result<T> + Send>(
    jobs: Vec<F>,
    what: &str,
) -> Vec<Result<T>> {
    std::thread::scope(|scope| {
        let handles: Vec<_> = jobs.into_iter().map(|job| scope.spawn(job)).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(anyhow!("{what} panicked"))))
            .collect()
    })
}

/// OpenCV's answer as a camera and the views' poses; `None` where its numbers diverged (are
/// not finite).
fn solved_from(
    model: LensModel,
    size: Size,
    views: usize,
    (rms_px, k, dist, rvecs, tvecs): (f64, Mat, Mat, Vector<Mat>, Vector<Mat>),
) -> Result<Option<Solved>> {
    let kv: Vec<f64> = (0..9)
        .map(|i| k.at_2d::<f64>(i / 3, i % 3).copied())
        .collect::<opencv::Result<_>>()?;
    let mut dv: Vec<f64> = (0..dist.total() as i32)
        .map(|i| dist.at::<f64>(i).copied())
        .collect::<opencv::Result<_>>()?;
    // OpenCV may hand back its longest vector (14) with the terms the model holds at zero.
    if dv.len() > model.coefficients() && dv[model.coefficients()..].iter().all(|&v| v == 0.0) {
        dv.truncate(model.coefficients());
    }
    if kv
        .iter()
        .chain(&dv)
        .chain([&rms_px])
        .any(|v| !v.is_finite())
    {
        return Ok(None);
    }
    let distortion = Distortion::for_model(model, &dv).map_err(|e| anyhow!("{e}"))?;
    let mut camera = CameraModel::new(
        kv[0],
        kv[4],
        kv[2],
        kv[5],
        distortion,
        size.width as u32,
        size.height as u32,
    );
    camera.skew = kv[1];
    let vec3 = |m: &Mat| -> Result<Vector3<f64>> {
        Ok(Vector3::new(
            *m.at::<f64>(0)?,
            *m.at::<f64>(1)?,
            *m.at::<f64>(2)?,
        ))
    };
    let camera_from_board = (0..views)
        .map(|i| {
            Ok(Pose::from_rvec_tvec(
                vec3(&rvecs.get(i)?)?,
                vec3(&tvecs.get(i)?)?,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Some(Solved {
        camera,
        camera_from_board,
        rms_px,
    }))
}

/// A model solved on all views and, to choose among models, on each of 5 folds.
struct Evaluated {
    all: Solved,
    folds: Vec<Solved>,
    held_out_px: Option<f64>,
}

const FOLDS: usize = 5;

/// `model` on all views, and with `hold_out` its held-out error: the views in 5 folds, each
/// fold's views posed by sgloc's PnP with the camera calibrated on the other folds. The simpler
/// model's answers (all views', each fold's) start the richer one's, and the folds' and the
/// all-views solves start each other's (a wide CCTV lens's solves were seen in false minima:
/// 0.33 px on all views where its folds' cameras fitted 0.13 px).
fn evaluate(
    model: LensModel,
    views: &[&View],
    object: &[Point3<f64>],
    fix_aspect_ratio: bool,
    simpler: Option<&Evaluated>,
    hold_out: bool,
) -> Result<Evaluated> {
    let first = solve(
        model,
        views,
        object,
        fix_aspect_ratio,
        FromIdentity::Solve,
        &simpler.map(|s| &s.all).into_iter().collect::<Vec<_>>(),
    )?;
    let all = first.best;
    if !hold_out {
        return Ok(Evaluated {
            all,
            folds: Vec::new(),
            held_out_px: None,
        });
    }
    // One fold's camera and its held-out views' squared errors and points.
    let fold_solve = |fold: usize| -> Result<(Solved, f64, usize)> {
        let train: Vec<&View> = views
            .iter()
            .enumerate()
            .filter(|(i, _)| i % FOLDS != fold)
            .map(|(_, v)| *v)
            .collect();
        // Each fold's solve is started from the solve on all views as well: only the lowest
        // error on the fold's own views is kept, so the held-out views pick no answer.
        let starts: Vec<&Solved> = simpler
            .and_then(|s| s.folds.get(fold))
            .into_iter()
            .chain([&all])
            .collect();
        let solved = solve(
            model,
            &train,
            object,
            fix_aspect_ratio,
            FromIdentity::Solve,
            &starts,
        )?
        .best;
        let (mut total, mut n) = (0.0, 0usize);
        for v in views.iter().skip(fold).step_by(FOLDS) {
            let pose = solve_pnp(&solved.camera, object, &pixels(v), &PnpOptions::default())
                .map_err(|e| anyhow!("{}: posing the held-out view: {e}", v.path.display()))?;
            total += squared_errors(&solved.camera, &pose.camera_from_world, object, v);
            n += object.len();
        }
        Ok((solved, total, n))
    };
    // The folds are independent solves (most of a large camera's calibration time): each on
    // its own thread, the answers gathered in fold order.
    let fold_solve = &fold_solve;
    let answers = each_on_its_thread(
        (0..FOLDS).map(|fold| move || fold_solve(fold)).collect(),
        "a fold's solve",
    );
    let (mut total, mut n, mut folds) = (0.0, 0usize, Vec::new());
    for answer in answers {
        let (solved, fold_total, fold_n) = answer?;
        total += fold_total;
        n += fold_n;
        folds.push(solved);
    }
    // From the identity it would repeat the first solve's answer: that answer is taken.
    let starts: Vec<&Solved> = [&all].into_iter().chain(&folds).collect();
    let all = solve(
        model,
        views,
        object,
        fix_aspect_ratio,
        FromIdentity::Known(first.from_identity.as_ref()),
        &starts,
    )?
    .best;
    Ok(Evaluated {
        all,
        folds,
        held_out_px: Some((total / n as f64).sqrt()),
    })
}

/// Calibrates the camera on the chessboard views: under `lens`, or under the model the views
/// support best, by held-out views' reprojection (the simplest pinhole model within
/// [`MODEL_MARGIN`] of the best pinhole model, or the fisheye where it does better than that).
pub fn calibrate(
    board: Board,
    square: f64,
    fix_aspect_ratio: bool,
    lens: Option<LensModel>,
    images: &[PathBuf],
    corners: Option<&CornerFile>,
) -> Result<Calibration> {
    let (views, rejected) = views(images, board, corners)?;
    if views.len() < 3 {
        bail!(
            "the board was found in {} images; calibration needs at least 3",
            views.len()
        );
    }
    let size = views[0].size;
    if let Some(v) = views.iter().find(|v| v.size != size) {
        bail!(
            "{} is {}x{}, the others {}x{}",
            v.path.display(),
            v.size.width,
            v.size.height,
            size.width,
            size.height
        );
    }
    let object = board.object_points(square);
    let all: Vec<&View> = views.iter().collect();
    let choose = lens.is_none() && views.len() >= MIN_VIEWS_TO_CHOOSE;
    let models: Vec<LensModel> = match lens {
        Some(model) => vec![model],
        // Too few views to hold any out: OpenCV's default model.
        None if !choose => vec![LensModel::Standard],
        // cv::fisheye cannot hold the aspect ratio.
        None => LensModel::ALL
            .into_iter()
            .filter(|m| !(fix_aspect_ratio && *m == LensModel::Fisheye))
            .collect(),
    };
    let mut trials = Vec::new();
    let mut solved: Vec<(LensModel, Evaluated)> = Vec::new();
    for model in models {
        // A richer pinhole model starts from the last pinhole model solved; the fisheye from the standard's K.
        let simpler = match model {
            LensModel::Standard => None,
            LensModel::Rational | LensModel::ThinPrism => solved
                .iter()
                .rev()
                .find(|s| s.0 != LensModel::Fisheye)
                .map(|s| &s.1),
            // The standard model's K, without its distortion.
            LensModel::Fisheye => solved
                .iter()
                .find(|s| s.0 == LensModel::Standard)
                .map(|s| &s.1),
        };
        match evaluate(model, &all, &object, fix_aspect_ratio, simpler, choose) {
            Ok(e) => {
                let errors = e.all.view_errors(&object, &all);
                let fit_px =
                    (errors.iter().sum::<f64>() / (errors.len() * object.len()) as f64).sqrt();
                trials.push(Ok(ModelTrial {
                    model,
                    held_out_px: e.held_out_px,
                    fit_px,
                }));
                solved.push((model, e));
            }
            Err(e) => trials.push(Err((model, format!("{e:#}")))),
        }
    }
    // The pinhole models nest (standard in rational in thin prism): of those within the margin
    // of the best pinhole model, the simplest. The fisheye is another projection, not a
    // simpler one: it is chosen where it predicts the held-out views better than that.
    let held = |s: &(LensModel, Evaluated)| s.1.held_out_px.unwrap_or(f64::INFINITY);
    let best_pinhole = solved
        .iter()
        .filter(|s| s.0 != LensModel::Fisheye)
        .map(held)
        .fold(f64::INFINITY, f64::min);
    let pinhole = solved.iter().position(|s| {
        s.0 != LensModel::Fisheye
            && (s.1.held_out_px.is_none() || held(s) <= best_pinhole * (1.0 + MODEL_MARGIN))
    });
    let fisheye = solved.iter().position(|s| s.0 == LensModel::Fisheye);
    let chosen = match (pinhole, fisheye) {
        (Some(p), Some(f)) => Some(if held(&solved[f]) < held(&solved[p]) {
            f
        } else {
            p
        }),
        (p, f) => p.or(f),
    }
    .ok_or_else(|| {
        anyhow!(
            "no lens model could be solved on the views: {}",
            describe_trials(&trials)
        )
    })?;
    let (model, Evaluated { all: chosen, .. }) = solved.swap_remove(chosen);
    let errors = chosen.view_errors(&object, &all);
    let per_view: Vec<(PathBuf, f64)> = views
        .iter()
        .zip(&errors)
        .map(|(v, e)| (v.path.clone(), (e / object.len() as f64).sqrt()))
        .collect();
    let avg_reprojection_error_px =
        (errors.iter().sum::<f64>() / (errors.len() * object.len()) as f64).sqrt();
    // Corners found to a fraction of a pixel fit one camera to a fraction of a pixel: views that
    // do not are not a calibration to localise with.
    let held_out_px = trials
        .iter()
        .flatten()
        .find(|t| t.model == model)
        .and_then(|t| t.held_out_px);
    if avg_reprojection_error_px > MAX_REPROJECTION_ERROR_PX {
        let (worst, e) = per_view
            .iter()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .expect("at least 3 views");
        bail!(
            "the views do not fit one camera: reprojection error {avg_reprojection_error_px:.2} px over {} views under the {} model (at most {MAX_REPROJECTION_ERROR_PX} px; worst {} at {e:.2} px; models tried: {}). {}",
            per_view.len(),
            model.name(),
            worst.display(),
            describe_trials(&trials),
            advice(&views, images, lens, false)
        );
    }
    // A camera the views fit but that does not predict the views left out of its solve is
    // not pinned down by them (the focal length traded against the boards' distance, or the
    // distortion against what the boards did not reach).
    if let Some(held) = held_out_px.filter(|&h| h > MAX_REPROJECTION_ERROR_PX) {
        bail!(
            "the views do not pin the camera down: it fits them to {avg_reprojection_error_px:.2} px under the {} model, but the views left out of each solve to {held:.2} px (at most {MAX_REPROJECTION_ERROR_PX} px; models tried: {}). {}",
            model.name(),
            describe_trials(&trials),
            advice(&views, images, lens, true)
        );
    }
    let extrinsics = chosen
        .camera_from_board
        .iter()
        .map(|p| {
            let (r, t) = (p.rvec(), p.translation);
            [r.x, r.y, r.z, t.x, t.y, t.z]
        })
        .collect();
    Ok(Calibration {
        camera: chosen.camera,
        avg_reprojection_error_px,
        per_view_px: per_view,
        rejected,
        extrinsics,
        trials,
    })
}

/// `standard 2.17 px held out (2.10 fit), ...`.
pub fn describe_trials(trials: &[Result<ModelTrial, (LensModel, String)>]) -> String {
    trials
        .iter()
        .map(|t| match t {
            Ok(t) => match t.held_out_px {
                Some(h) => format!(
                    "{} {h:.3} px held out ({:.3} px fit)",
                    t.model.name(),
                    t.fit_px
                ),
                None => format!("{} {:.3} px fit", t.model.name(), t.fit_px),
            },
            Err((model, e)) => format!("{} not solved ({e})", model.name()),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// What to change when the views do not calibrate: the image's corners the board never
/// reached, compressed views, too few views, and the lens models not tried.
fn advice(views: &[View], images: &[PathBuf], lens: Option<LensModel>, unpinned: bool) -> String {
    let size = views[0].size;
    let (w, h) = (f64::from(size.width), f64::from(size.height));
    // The image's corner regions: the outer fifth of each side.
    let reached = |right: bool, bottom: bool| {
        views.iter().any(|v| {
            v.corners.iter().any(|c| {
                let (x, y) = (f64::from(c.x) / w, f64::from(c.y) / h);
                (if right { x > 0.8 } else { x < 0.2 }) && (if bottom { y > 0.8 } else { y < 0.2 })
            })
        })
    };
    let mut advice = Vec::new();
    // A camera the views fit but do not pin down: the focal length traded against distance.
    if unpinned {
        advice.push("tilt the board more (30-45 degrees) and bring it closer, so the views tell the focal length from the board's distance".to_owned());
    }
    let missing: Vec<&str> = [
        (false, false, "top-left"),
        (true, false, "top-right"),
        (false, true, "bottom-left"),
        (true, true, "bottom-right"),
    ]
    .into_iter()
    .filter(|(r, b, _)| !reached(*r, *b))
    .map(|(_, _, name)| name)
    .collect();
    if !missing.is_empty() {
        advice.push(format!(
            "take views with the board near the image's {} corner{} (no board corner reaches the outer fifth there; a wide lens's distortion is strongest in the corners)",
            missing.join(", "),
            if missing.len() > 1 { "s" } else { "" }
        ));
    }
    let jpeg = images
        .iter()
        .filter(|p| std::fs::read(p).is_ok_and(|b| b.starts_with(&[0xFF, 0xD8, 0xFF])))
        .count();
    if jpeg > 0 {
        advice.push(format!("save the views without compression (PNG, or the camera's raw frames): {jpeg} of {} are JPEG, whose blocks move the corners", images.len()));
    }
    if views.len() < 15 {
        advice.push(format!(
            "take more views (15-25): the board was found in {}",
            views.len()
        ));
    }
    if lens.is_some() {
        advice.push("leave out --lens, so the model the views support is chosen".into());
    }
    if advice.is_empty() {
        "Retake the worst views, with the board still, sharp and evenly lit.".into()
    } else {
        format!("To calibrate: {}.", advice.join("; "))
    }
}

/// OpenCV's calibration flags of the model (`cv::fisheye`'s for the fisheye).
fn calibration_flags(model: LensModel, fix_aspect_ratio: bool) -> i32 {
    let aspect = if fix_aspect_ratio {
        calib3d::CALIB_FIX_ASPECT_RATIO
    } else {
        0
    };
    match model {
        LensModel::Standard => aspect,
        LensModel::Rational => aspect | calib3d::CALIB_RATIONAL_MODEL,
        LensModel::ThinPrism => {
            aspect | calib3d::CALIB_RATIONAL_MODEL | calib3d::CALIB_THIN_PRISM_MODEL
        }
        LensModel::Fisheye => {
            calib3d::Fisheye_CALIB_RECOMPUTE_EXTRINSIC | calib3d::Fisheye_CALIB_FIX_SKEW
        }
    }
}

/// The camera file OpenCV's sample writes (and `CameraModel::load` reads).
pub fn calibration_yaml(
    c: &Calibration,
    board: Board,
    square: f64,
    fix_aspect_ratio: bool,
) -> String {
    let mut extra = vec![
        ("nframes", c.per_view_px.len().to_string()),
        ("board_width", board.cols.to_string()),
        ("board_height", board.rows.to_string()),
        ("square_size", format!("{square:.16e}")),
        (
            "flags",
            calibration_flags(c.camera.distortion.model(), fix_aspect_ratio).to_string(),
        ),
        (
            "avg_reprojection_error",
            format!("{:.16e}", c.avg_reprojection_error_px),
        ),
        (
            "lens_models_tried",
            format!(
                "\"{}\"",
                describe_trials(&c.trials).replace(['"', '\\'], "'")
            ),
        ),
    ];
    if fix_aspect_ratio {
        extra.push(("aspectRatio", "1.".into()));
    }
    let mut text = c.camera.to_opencv_yaml(&extra);
    let per_view: Vec<f64> = c.per_view_px.iter().map(|(_, e)| *e).collect();
    text += &sgloc_geometry::camera::yaml::opencv_matrix(
        "per_view_reprojection_errors",
        per_view.len(),
        1,
        &per_view,
    );
    let flat: Vec<f64> = c.extrinsics.iter().flatten().copied().collect();
    text += &sgloc_geometry::camera::yaml::opencv_matrix(
        "extrinsic_parameters",
        c.extrinsics.len(),
        6,
        &flat,
    );
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_geometry::{Fisheye, Polynomial};

    fn k_mat(c: &CameraModel) -> Mat {
        Mat::from_slice_2d(&[[c.fx, c.skew, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]]).unwrap()
    }

    /// sgloc's projection of each model is OpenCV's (`projectPoints`, `fisheye::projectPoints`),
    /// so a camera file OpenCV wrote reads as the camera it calibrated.
    #[test]
    fn every_model_projects_as_opencv_does() {
        let prism = Polynomial {
            k1: -0.3,
            k2: 0.09,
            p1: 0.001,
            p2: -0.0007,
            k3: -0.01,
            k4: 0.02,
            k5: -0.003,
            k6: 0.001,
            s1: 0.002,
            s2: -0.0004,
            s3: -0.0015,
            s4: 0.0003,
        };
        let fisheye = Fisheye {
            k1: 0.03,
            k2: -0.01,
            k3: 0.002,
            k4: -0.0004,
        };
        let points: Vec<Point3f> = (0..60)
            .map(|i| {
                let (a, b) = ((i as f32 * 0.37).sin(), (i as f32 * 0.53).cos());
                Point3f::new(1.4 * a, 0.9 * b, 1.0 + 0.02 * i as f32)
            })
            .collect();
        for distortion in [Distortion::Polynomial(prism), Distortion::Fisheye(fisheye)] {
            let camera = CameraModel {
                skew: 0.0,
                ..CameraModel::new(900.0, 901.0, 960.5, 540.2, distortion, 1920, 1080)
            };
            let (r, t) = (
                Mat::from_slice(&[0.0f64, 0.0, 0.0]).unwrap(),
                Mat::from_slice(&[0.0f64, 0.0, 0.0]).unwrap(),
            );
            let coefficients = distortion.to_vec();
            let d = Mat::from_slice(&coefficients).unwrap();
            let mut projected = Vector::<Point2f>::new();
            let object = Vector::<Point3f>::from_slice(&points);
            match distortion.model() {
                LensModel::Fisheye => calib3d::fisheye_project_points_vec_def(
                    &object,
                    &mut projected,
                    &r,
                    &t,
                    &k_mat(&camera),
                    &d,
                )
                .unwrap(),
                _ => calib3d::project_points_def(
                    &object,
                    &r,
                    &t,
                    &k_mat(&camera),
                    &d,
                    &mut projected,
                )
                .unwrap(),
            }
            for (p, q) in points.iter().zip(projected.iter()) {
                let ours = camera
                    .project(&Vector3::new(
                        f64::from(p.x),
                        f64::from(p.y),
                        f64::from(p.z),
                    ))
                    .unwrap();
                // OpenCV projects in double and hands back float: within float's rounding.
                assert!(
                    (ours.x - f64::from(q.x)).abs() < 2e-3
                        && (ours.y - f64::from(q.y)).abs() < 2e-3,
                    "{:?}: {ours} vs {q:?}",
                    distortion.model()
                );
            }
        }
    }

    fn view(name: &str, corners: &[(f32, f32)]) -> View {
        View {
            path: PathBuf::from(name),
            size: Size::new(1000, 800),
            corners: corners.iter().map(|&(x, y)| Point2f::new(x, y)).collect(),
        }
    }

    /// A refusal says what to change: the image corners no board reached, compressed views,
    /// too few views.
    #[test]
    fn a_refusal_says_what_to_change() {
        let dir = std::env::temp_dir().join(format!("sgloc-advice-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let jpeg = dir.join("a.jpg");
        std::fs::write(&jpeg, [0xFF, 0xD8, 0xFF, 0xE0, 0, 0]).unwrap();
        let png = dir.join("b.png");
        std::fs::write(&png, [0x89, b'P', b'N', b'G']).unwrap();
        // Boards in the middle and in the top-left corner only.
        let views = [
            view("a.jpg", &[(400.0, 300.0), (600.0, 500.0)]),
            view("b.png", &[(50.0, 40.0), (300.0, 200.0)]),
        ];
        let advice = advice(&views, &[jpeg, png], None, false);
        assert!(
            advice.contains("top-right, bottom-left, bottom-right corners")
                && !advice.contains("top-left"),
            "{advice}"
        );
        assert!(advice.contains("1 of 2 are JPEG"), "{advice}");
        assert!(
            advice.contains("more views (15-25): the board was found in 2"),
            "{advice}"
        );
        let covered: Vec<View> = (0..16)
            .map(|k| {
                view(
                    "v",
                    &[(
                        20.0 + 960.0 * (k % 2) as f32,
                        20.0 + 760.0 * (k / 2 % 2) as f32,
                    )],
                )
            })
            .collect();
        let advice = super::advice(&covered, &[], Some(LensModel::Standard), false);
        assert!(
            advice.contains("leave out --lens") && !advice.contains("corner"),
            "{advice}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_sub_pixel_window_stays_short_of_the_next_corner() {
        let board = Board { cols: 3, rows: 2 };
        let grid = |pitch: f32| -> Vector<Point2f> {
            (0..6)
                .map(|i| {
                    Point2f::new(
                        100.0 + pitch * (i % 3) as f32,
                        100.0 + pitch * (i / 3) as f32,
                    )
                })
                .collect()
        };
        assert_eq!(sub_pixel_half_window(&grid(40.0), board), 11);
        assert_eq!(sub_pixel_half_window(&grid(16.0), board), 7);
        assert_eq!(sub_pixel_half_window(&grid(4.0), board), 3);
    }
}
