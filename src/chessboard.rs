//! Chessboard tools: Zhang intrinsic calibration (OpenCV's `calibrateCamera`, as the paper and
//! OpenCV's `samples/cpp/calibration.cpp` do it) and per-image extrinsics with sgloc's own
//! solver. Corner detection follows OpenCV's calibration sample exactly, so the results can be
//! compared with its published output.

use anyhow::{anyhow, bail, Context as _, Result};
use nalgebra::{Point2, Point3};
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use sgloc_geometry::camera::{CameraModel, Distortion};
use sgloc_geometry::pose::{solve_pnp, PnpOptions, PoseSolution};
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
        let (c, r) = s.split_once(['x', 'X']).ok_or_else(|| format!("`{s}`: use COLSxROWS, e.g. 9x6"))?;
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
            .flat_map(|y| (0..self.cols).map(move |x| Point3::new(x as f64 * square, y as f64 * square, 0.0)))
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
/// the sample's search; `cornerSubPix` at full resolution either way. `Ok(None)` when the
/// board is not in the image.
pub fn detect(path: &Path, board: Board) -> Result<Option<View>> {
    let gray = read_gray(path)?;
    let pattern = Size::new(board.cols, board.rows);
    let mut corners = Vector::<Point2f>::new();
    let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_FAST_CHECK | calib3d::CALIB_CB_NORMALIZE_IMAGE;
    if gray.cols() > SEARCH_WIDTH_PX {
        let scale = SEARCH_WIDTH_PX as f64 / gray.cols() as f64;
        let mut small = Mat::default();
        imgproc::resize(&gray, &mut small, Size::default(), scale, scale, imgproc::INTER_AREA)?;
        // Flags 0: NORMALIZE_IMAGE lost most of these boards to SB.
        if !calib3d::find_chessboard_corners_sb(&small, pattern, &mut corners, 0)?
            && !calib3d::find_chessboard_corners(&small, pattern, &mut corners, flags)?
        {
            return Ok(None);
        }
        // Pixel centres map as (x + 0.5) / scale - 0.5.
        let scaled: Vec<Point2f> = corners
            .iter()
            .map(|c| Point2f::new(((c.x as f64 + 0.5) / scale - 0.5) as f32, ((c.y as f64 + 0.5) / scale - 0.5) as f32))
            .collect();
        corners = Vector::from_slice(&scaled);
    } else if !calib3d::find_chessboard_corners(&gray, pattern, &mut corners, flags)? {
        return Ok(None);
    }
    let criteria = TermCriteria::new(opencv::core::TermCriteria_EPS + opencv::core::TermCriteria_COUNT, 30, 0.1)?;
    imgproc::corner_sub_pix(&gray, &mut corners, Size::new(11, 11), Size::new(-1, -1), criteria)?;
    Ok(Some(View { path: path.to_path_buf(), size: gray.size()?, corners }))
}

/// Corners detected elsewhere (another detector, or a reference run), by image file name:
/// JSON `{"views": [{"image": NAME, "corners": [[x, y], ...]}]}`.
pub struct CornerFile {
    path: PathBuf,
    views: std::collections::HashMap<String, Vector<Point2f>>,
}

impl CornerFile {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let json: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
        let mut views = std::collections::HashMap::new();
        let list = json["views"].as_array().ok_or_else(|| anyhow!("{}: field `views` must be a list", path.display()))?;
        for (i, v) in list.iter().enumerate() {
            let err = |what: &str| anyhow!("{}: views[{i}]: {what}", path.display());
            let name = v["image"].as_str().ok_or_else(|| err("field `image` must be a file name"))?;
            let corners = v["corners"].as_array().ok_or_else(|| err("field `corners` must be a list of [x, y]"))?;
            let corners = corners
                .iter()
                .map(|c| match (c[0].as_f64(), c[1].as_f64()) {
                    (Some(x), Some(y)) => Ok(Point2f::new(x as f32, y as f32)),
                    _ => Err(err("a corner is not [x, y]")),
                })
                .collect::<Result<Vector<Point2f>>>()?;
            views.insert(name.to_owned(), corners);
        }
        Ok(Self { path: path.to_path_buf(), views })
    }

    fn view(&self, image: &Path, board: Board) -> Result<View> {
        let name = image.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let corners = self
            .views
            .get(&name)
            .ok_or_else(|| anyhow!("{}: no corners for image {name}", self.path.display()))?;
        if corners.len() != (board.cols * board.rows) as usize {
            bail!("{}: image {name} has {} corners, the {}x{} board {}", self.path.display(), corners.len(), board.cols, board.rows, board.cols * board.rows);
        }
        let size = read_gray(image)?.size()?;
        Ok(View { path: image.to_path_buf(), size, corners: corners.clone() })
    }
}

/// Each image's corners, detected or from a corner file; images without the board come back
/// in the second list.
pub fn views(images: &[PathBuf], board: Board, corners: Option<&CornerFile>) -> Result<(Vec<View>, Vec<PathBuf>)> {
    // OpenCV's board search runs on one core and takes seconds a large view: the views are
    // searched on every core, each image's result kept in its place.
    let searched: Vec<Result<Option<View>>> = match corners {
        Some(file) => images.iter().map(|path| file.view(path, board).map(Some)).collect(),
        None => {
            let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(images.len().max(1));
            let next = std::sync::atomic::AtomicUsize::new(0);
            let slots: Vec<std::sync::Mutex<Option<Result<Option<View>>>>> = images.iter().map(|_| std::sync::Mutex::new(None)).collect();
            std::thread::scope(|scope| {
                for _ in 0..threads {
                    scope.spawn(|| loop {
                        let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let Some(path) = images.get(k) else { break };
                        *slots[k].lock().unwrap_or_else(|e| e.into_inner()) = Some(detect(path, board));
                    });
                }
            });
            slots.into_iter().map(|s| s.into_inner().unwrap_or_else(|e| e.into_inner()).expect("every view searched")).collect()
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
    view.corners.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y))).collect()
}

/// `sgloc pose`: one line per image: name, rvec, tvec, RMS reprojection error.
pub fn pose(camera_file: &Path, board: Board, square: f64, images: &[PathBuf], corners: Option<&CornerFile>) -> Result<Vec<(PathBuf, PoseSolution)>> {
    let camera = CameraModel::load(camera_file).map_err(|e| anyhow!("{e}"))?;
    let object = board.object_points(square);
    let (views, rejected) = views(images, board, corners)?;
    if let Some(path) = rejected.first() {
        bail!("{}: chessboard {}x{} not found", path.display(), board.cols, board.rows);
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
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    format!(
        "{name} rvec {:.12e} {:.12e} {:.12e} tvec {:.12e} {:.12e} {:.12e} rms_px {:.12e}",
        r.x, r.y, r.z, t.x, t.y, t.z, s.report.rms_block_norm
    )
}

/// The largest reprojection error a calibration is given out with, px (OpenCV's own left
/// set, found by its sample, fits to 0.39 px; the simulator's views to 0.06–0.25 px).
const MAX_REPROJECTION_ERROR_PX: f64 = 1.0;

/// Result of `calibrate-intrinsics`.
pub struct Calibration {
    pub camera: CameraModel,
    /// sqrt(Σ‖proj − img‖² / N) over all corners of the used views (OpenCV's sample's figure).
    pub avg_reprojection_error_px: f64,
    pub per_view_px: Vec<(PathBuf, f64)>,
    /// Images in which the board was not found.
    pub rejected: Vec<PathBuf>,
    pub extrinsics: Vec<[f64; 6]>,
}

pub fn calibrate(board: Board, square: f64, fix_aspect_ratio: bool, images: &[PathBuf], corners: Option<&CornerFile>) -> Result<Calibration> {
    let (views, rejected) = views(images, board, corners)?;
    if views.len() < 3 {
        bail!("the board was found in {} images; calibration needs at least 3", views.len());
    }
    let size = views[0].size;
    if let Some(v) = views.iter().find(|v| v.size != size) {
        bail!("{} is {}x{}, the others {}x{}", v.path.display(), v.size.width, v.size.height, size.width, size.height);
    }
    let object: Vector<Point3f> = board
        .object_points(square)
        .iter()
        .map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32))
        .collect();
    let mut object_points = Vector::<Vector<Point3f>>::new();
    let mut image_points = Vector::<Vector<Point2f>>::new();
    for v in &views {
        object_points.push(object.clone());
        image_points.push(v.corners.clone());
    }
    // K starts as the identity, as in OpenCV's sample; with FIX_ASPECT_RATIO fx/fy stays at its ratio 1.
    let aspect = if fix_aspect_ratio { calib3d::CALIB_FIX_ASPECT_RATIO } else { 0 };
    let criteria = TermCriteria::new(opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS, 30, f64::EPSILON)?;
    let solve = |flags: i32, start: Option<(&Mat, &Mat)>| -> Result<(f64, Mat, Mat, Vector<Mat>, Vector<Mat>)> {
        let (mut k, mut dist) = match start {
            Some((k, dist)) => (k.try_clone()?, dist.try_clone()?),
            None => (Mat::eye(3, 3, opencv::core::CV_64F)?.to_mat()?, Mat::default()),
        };
        let (mut rvecs, mut tvecs) = (Vector::<Mat>::new(), Vector::<Mat>::new());
        let guess = if start.is_some() { calib3d::CALIB_USE_INTRINSIC_GUESS } else { 0 };
        let rms = calib3d::calibrate_camera(&object_points, &image_points, size, &mut k, &mut dist, &mut rvecs, &mut tvecs, flags | guess | aspect, criteria)?;
        Ok((rms, k, dist, rvecs, tvecs))
    };
    let mut best = solve(0, None)?;
    // Beyond OpenCV's own sets' size (the sample's recipe, kept exactly up to that width), a
    // wide lens can leave the sample's solve in a false minimum (every view several pixels off,
    // k2 and k3 in the tens): solved again with k3 held at 0, and from there with k3 free, the
    // lowest error kept.
    if size.width > SEARCH_WIDTH_PX {
        let held = solve(calib3d::CALIB_FIX_K3, None)?;
        let freed = solve(0, Some((&held.1, &held.2)))?;
        for candidate in [held, freed] {
            if candidate.0 < best.0 {
                best = candidate;
            }
        }
    }
    let (_, k, dist, rvecs, tvecs) = best;

    let kv: Vec<f64> = (0..9).map(|i| *k.at_2d::<f64>(i / 3, i % 3).unwrap()).collect();
    let dv: Vec<f64> = (0..dist.total() as i32).map(|i| *dist.at::<f64>(i).unwrap()).collect();
    let mut camera = CameraModel::new(kv[0], kv[4], kv[2], kv[5], Distortion::from_slice(&dv).map_err(|e| anyhow!("{e}"))?, size.width as u32, size.height as u32);
    camera.skew = kv[1];

    let mut total_sq = 0.0;
    let mut total_n = 0usize;
    let mut per_view = Vec::new();
    let mut extrinsics = Vec::new();
    for (i, v) in views.iter().enumerate() {
        let mut projected = Vector::<Point2f>::new();
        let (r, t) = (rvecs.get(i)?, tvecs.get(i)?);
        calib3d::project_points_def(&object, &r, &t, &k, &dist, &mut projected)?;
        let sq: f64 = projected
            .iter()
            .zip(v.corners.iter())
            .map(|(p, q)| f64::from(p.x - q.x).powi(2) + f64::from(p.y - q.y).powi(2))
            .sum();
        total_sq += sq;
        total_n += object.len();
        per_view.push((v.path.clone(), (sq / object.len() as f64).sqrt()));
        let e = |m: &Mat, j: i32| *m.at::<f64>(j).unwrap();
        extrinsics.push([e(&r, 0), e(&r, 1), e(&r, 2), e(&t, 0), e(&t, 1), e(&t, 2)]);
    }
    let avg_reprojection_error_px = (total_sq / total_n as f64).sqrt();
    // Corners found to a fraction of a pixel fit one camera to a fraction of a pixel: views that
    // do not are not a calibration to localise with.
    if avg_reprojection_error_px > MAX_REPROJECTION_ERROR_PX {
        let (worst, e) = per_view.iter().max_by(|a, b| a.1.total_cmp(&b.1)).expect("at least 3 views");
        bail!(
            "the views do not fit one camera: reprojection error {avg_reprojection_error_px:.2} px over {} views (at most {MAX_REPROJECTION_ERROR_PX} px; worst {} at {e:.2} px)",
            per_view.len(),
            worst.display()
        );
    }
    Ok(Calibration {
        camera,
        avg_reprojection_error_px,
        per_view_px: per_view,
        rejected,
        extrinsics,
    })
}

/// The camera file OpenCV's sample writes (and `CameraModel::load` reads).
pub fn calibration_yaml(c: &Calibration, board: Board, square: f64, fix_aspect_ratio: bool) -> String {
    let mut extra = vec![
        ("nframes", c.per_view_px.len().to_string()),
        ("board_width", board.cols.to_string()),
        ("board_height", board.rows.to_string()),
        ("square_size", format!("{square:.16e}")),
        ("flags", if fix_aspect_ratio { "2".to_owned() } else { "0".to_owned() }),
        ("avg_reprojection_error", format!("{:.16e}", c.avg_reprojection_error_px)),
    ];
    if fix_aspect_ratio {
        extra.push(("aspectRatio", "1.".into()));
    }
    let mut text = c.camera.to_opencv_yaml(&extra);
    let per_view: Vec<f64> = c.per_view_px.iter().map(|(_, e)| *e).collect();
    text += &sgloc_geometry::camera::yaml::opencv_matrix("per_view_reprojection_errors", per_view.len(), 1, &per_view);
    let flat: Vec<f64> = c.extrinsics.iter().flatten().copied().collect();
    text += &sgloc_geometry::camera::yaml::opencv_matrix("extrinsic_parameters", c.extrinsics.len(), 6, &flat);
    text
}
