//! Image formation: a ray per pixel corner through the true camera model (with distortion); a
//! pixel whose four corners see one surface takes their mean, a pixel that straddles an edge
//! is supersampled on a regular grid (more densely on markers), so edges land to a small
//! fraction of a pixel. Then lamp falloff and vignetting, defocus blur, shot and read noise.
//! Deterministic for a seed and parallel over rows. A frame from a camera pose whose background
//! was traced before (`StaticView`) traces only the tiles its moving objects may cover, and in
//! them supersamples only the pixels whose corners see an object (the rest is the view's).

use crate::scenario::RenderSpec;
use crate::scene::{class_of, is_background, Scene, MARKER_CLASS};
use anyhow::Result;
use nalgebra::{Point2, Point3, Vector3};
use sgloc_geometry::pose::Pose;
use sgloc_geometry::CameraModel;

/// Camera-frame rays (z = 1) through every pixel corner, computed once per camera model
/// (undistortion is the costly part and does not change between frames).
#[derive(Debug, Clone)]
pub struct RayGrid {
    /// The camera the rays are of (where a point lands, for the cells' corners).
    camera: CameraModel,
    pub width: usize,
    pub height: usize,
    /// (width + 1) x (height + 1) corners, row-major; corner (i, j) is at pixel (i − ½, j − ½).
    rays: Vec<[f64; 2]>,
    /// Per `TILE_PX` tile, row-major: the box [x min, y min, x max, y max] of its corners' rays
    /// (every ray through the tile is inside it: a pixel's rays are blends of its corners').
    tile_bounds: Vec<[f64; 4]>,
}

impl RayGrid {
    /// Whether `camera` can be traced, without building the grid: its pixel corners on a
    /// coarse grid and along the image's three outermost rows and columns (where a distortion
    /// model fails first) undistort, and its radial distortion grows with the radius out past
    /// the farthest of them (a model that folds over maps two rays to one pixel: no lens).
    pub fn check(camera: &CameraModel) -> Result<()> {
        let (width, height) = (camera.width_px as usize, camera.height_px as usize);
        let step = 32;
        let edge = |n: usize| (0..3).chain(n.saturating_sub(2)..=n);
        let xs: Vec<usize> = (0..=width).step_by(step).chain(edge(width)).collect();
        let ys: Vec<usize> = (0..=height).step_by(step).chain(edge(height)).collect();
        // The farthest pixel corner from the axis, in distorted normalised coordinates.
        let mut farthest: f64 = 0.0;
        let mut at = |i: usize, j: usize| -> Result<()> {
            let px = Point2::new(i as f64 - 0.5, j as f64 - 0.5);
            camera
                .normalize(&px)
                .map_err(|e| anyhow::anyhow!("camera model: corner row {j}: {e}"))?;
            let yd = (px.y - camera.cy) / camera.fy;
            let xd = (px.x - camera.cx - camera.skew * yd) / camera.fx;
            farthest = farthest.max(xd.hypot(yd));
            Ok(())
        };
        for &j in &ys {
            for &i in &xs {
                at(i, j)?;
            }
        }
        for j in 0..=height {
            for i in edge(width) {
                at(i, j)?;
            }
        }
        for i in 0..=width {
            for j in edge(height) {
                at(i, j)?;
            }
        }
        // The radial distortion must grow past the farthest corner before it turns back.
        let radial = |r: f64| camera.distortion.radial(r);
        let (step, mut r) = (0.002, 0.0);
        while radial(r) < 1.05 * farthest {
            if radial(r + step) <= radial(r) || r > 20.0 {
                anyhow::bail!(
                    "camera model: the radial distortion turns back at {r:.3} of the focal length, before the image's corners ({farthest:.3}, distorted): no lens maps so"
                );
            }
            r += step;
        }
        Ok(())
    }

    pub fn new(camera: &CameraModel) -> Result<Self> {
        let (width, height) = (camera.width_px as usize, camera.height_px as usize);
        let rows = parallel_rows(height + 1, |j| {
            (0..=width)
                .map(|i| {
                    let px = Point2::new(i as f64 - 0.5, j as f64 - 0.5);
                    camera.normalize(&px).map(|n| [n.x, n.y])
                })
                .collect::<Result<Vec<_>, _>>()
        });
        let mut rays = Vec::with_capacity((width + 1) * (height + 1));
        for (j, row) in rows.into_iter().enumerate() {
            rays.extend(row.map_err(|e| anyhow::anyhow!("camera model: corner row {j}: {e}"))?);
        }
        let (cols, tile_rows) = (width.div_ceil(TILE_PX), height.div_ceil(TILE_PX));
        let mut tile_bounds = vec![
            [
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY
            ];
            cols * tile_rows
        ];
        for j in 0..=height {
            for i in 0..=width {
                let [x, y] = rays[j * (width + 1) + i];
                // A corner on a tile's edge belongs to every tile it bounds.
                for tj in j.saturating_sub(1) / TILE_PX..=(j / TILE_PX).min(tile_rows - 1) {
                    for ti in i.saturating_sub(1) / TILE_PX..=(i / TILE_PX).min(cols - 1) {
                        let b = &mut tile_bounds[tj * cols + ti];
                        *b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
                    }
                }
            }
        }
        Ok(Self {
            camera: camera.clone(),
            width,
            height,
            rays,
            tile_bounds,
        })
    }

    fn corner(&self, i: usize, j: usize) -> [f64; 2] {
        self.rays[j * (self.width + 1) + i]
    }

    /// The camera-frame ray at (u, v) within pixel (i, j), u, v in [0, 1], bilinear between its
    /// corners (the distortion is smooth over a pixel).
    fn ray(&self, i: usize, j: usize, u: f64, v: f64) -> Vector3<f64> {
        let (a, b, c, d) = (
            self.corner(i, j),
            self.corner(i + 1, j),
            self.corner(i, j + 1),
            self.corner(i + 1, j + 1),
        );
        let lerp = |k: usize| {
            (a[k] * (1.0 - u) + b[k] * u) * (1.0 - v) + (c[k] * (1.0 - u) + d[k] * u) * v
        };
        Vector3::new(lerp(0), lerp(1), 1.0)
    }
}

/// Runs `f(row)` for every row on all cores, in row order.
pub fn parallel_rows<T: Send>(rows: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    use rayon::prelude::*;
    (0..rows).into_par_iter().map(&f).collect()
}

/// The light: a lamp beside the camera, with falloff, plus diffuse light from the chamber.
#[derive(Debug, Clone, Copy)]
pub struct Lighting {
    pub lamp: Point3<f64>,
    pub ambient: f64,
    /// Distance at which the lamp gives irradiance 1 head-on.
    pub reference_mm: f64,
}

impl Lighting {
    /// What a surface sends to the eye at `eye`: Lambert's diffuse light, and a glossy
    /// surface's glint where it mirrors the lamp towards the eye (Phong's lobe).
    fn radiance(&self, hit: &crate::scene::Hit, eye: &Point3<f64>) -> f64 {
        let (point, normal) = (&hit.point, &hit.normal);
        let to_lamp = self.lamp - point;
        let d2 = to_lamp.norm_squared();
        let cos = (normal.dot(&to_lamp) / d2.sqrt()).max(0.0);
        let irradiance = cos * self.reference_mm * self.reference_mm / d2;
        let diffuse = hit.albedo as f64 * (irradiance + self.ambient);
        if hit.gloss <= 0.0 || cos <= 0.0 {
            return diffuse;
        }
        let l = to_lamp / d2.sqrt();
        let mirrored = 2.0 * normal.dot(&l) * normal - l;
        let to_eye = (eye - point).normalize();
        let lobe = mirrored.dot(&to_eye).max(0.0).powi(GLINT_EXPONENT);
        diffuse + hit.gloss as f64 * lobe * self.reference_mm * self.reference_mm / d2
    }
}

/// Phong's exponent of a glossy surface's glint: a wet, brushed sheet mirrors the lamp into a
/// spot some ten degrees across.
const GLINT_EXPONENT: i32 = 60;

/// Grey level of radiance 1 at exposure 1.
const FULL_SCALE_DN: f64 = 200.0;

/// One rendered frame, 8-bit grey, row-major, `width` bytes a row.
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

/// A pixel's kind: its four corners see one surface (their mean is its value).
const FLAT: u8 = 0;
/// It straddles an edge (supersampled).
const EDGE: u8 = 1;
/// It straddles a marker's edge (supersampled more densely).
const MARKER_EDGE: u8 = 2;
/// Its corners see only the background, on more than one surface: it is the background's
/// pixel, supersampled without the objects (an object that pokes in without reaching a corner
/// is too thin to matter, as for a flat pixel; the plates' cell corners are sampled anyway).
const BACKGROUND_EDGE: u8 = 3;
/// Its corners see only the background and the view under the frame already has that pixel:
/// it is kept, not traced again (the view holds what `BACKGROUND_EDGE` or `FLAT` would give).
const KEPT: u8 = 4;

/// Side of the square tiles in which a frame's moving objects are traced again over a
/// `StaticView` (16 px: a 2560x1440 frame has 14,400).
const TILE_PX: usize = 16;

/// The buffers a frame is made in, kept from frame to frame: a fresh 15 MB buffer costs more
/// in page faults (and its release in TLB shootdowns across the cores) than filling it.
/// Only what a frame's traced tiles write is read back, so nothing needs clearing.
#[derive(Default)]
pub struct Scratch {
    /// Every traced pixel corner's surface id and radiance.
    ids: Vec<u64>,
    corner_radiance: Vec<f64>,
    /// Each traced pixel's kind (`FLAT`, `EDGE`, `MARKER_EDGE`, `BACKGROUND_EDGE`, `KEPT`).
    kinds: Vec<u8>,
    /// Each traced pixel's radiance.
    radiance: Vec<f64>,
    /// The frame before defocus, and after defocus along its rows.
    image: Vec<f32>,
    rows_blurred: Vec<f32>,
}

impl Scratch {
    /// The buffers at the size of a `w` x `h` frame.
    fn sized(&mut self, w: usize, h: usize) -> &mut Self {
        fn size<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
            if v.len() != n {
                *v = vec![T::default(); n];
            }
        }
        size(&mut self.ids, (w + 1) * (h + 1));
        size(&mut self.corner_radiance, (w + 1) * (h + 1));
        size(&mut self.kinds, w * h);
        size(&mut self.radiance, w * h);
        size(&mut self.image, w * h);
        size(&mut self.rows_blurred, w * h);
        self
    }
}

/// The tiles of a frame to trace (all of them, or those a moving object may cover), and per
/// tile the objects a ray through it may meet (`Scene::trace_among`'s bits).
struct Tiles {
    cols: usize,
    rows: usize,
    dirty: Vec<bool>,
    objects: Vec<u64>,
}

impl Tiles {
    fn none(w: usize, h: usize) -> Self {
        let (cols, rows) = (w.div_ceil(TILE_PX), h.div_ceil(TILE_PX));
        Self {
            cols,
            rows,
            dirty: vec![false; cols * rows],
            objects: vec![u64::MAX; cols * rows],
        }
    }

    fn all(w: usize, h: usize) -> Self {
        let mut tiles = Self::none(w, h);
        tiles.dirty.fill(true);
        tiles
    }

    /// The objects a ray through pixel (i, j), or through pixel corner (i, j), may meet.
    fn objects_at(&self, i: usize, j: usize) -> u64 {
        self.objects
            [(j / TILE_PX).min(self.rows - 1) * self.cols + (i / TILE_PX).min(self.cols - 1)]
    }

    /// The columns of the traced tiles in pixel row `j`.
    fn in_row(&self, j: usize) -> impl Iterator<Item = usize> + '_ {
        let r = (j / TILE_PX).min(self.rows - 1);
        self.dirty[r * self.cols..(r + 1) * self.cols]
            .iter()
            .enumerate()
            .filter(|(_, d)| **d)
            .map(|(t, _)| t)
    }

    fn count(&self) -> usize {
        self.dirty.iter().filter(|&&d| d).count()
    }

    /// Every tile in which a ray may meet one of `scene`'s objects (plates and hoses), and the
    /// tiles around those: a pixel's value also depends on its neighbours' kinds, and the
    /// defocus reaches past a tile's edge. `None` when an object reaches behind the camera.
    fn of_objects(scene: &Scene, grid: &RayGrid, camera_from_world: &Pose) -> Option<Self> {
        let mut hit = Self::none(grid.width, grid.height);
        hit.objects.fill(0);
        for (bit, lo, hi) in scene.object_boxes() {
            let mut rect = [
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
            ];
            for k in 0..8 {
                let corner = Point3::new(
                    if k & 1 == 0 { lo.x } else { hi.x },
                    if k & 2 == 0 { lo.y } else { hi.y },
                    if k & 4 == 0 { lo.z } else { hi.z },
                );
                let p = camera_from_world.transform(&corner);
                if p.z <= 1e-3 {
                    return None;
                }
                let (x, y) = (p.x / p.z, p.y / p.z);
                rect = [
                    rect[0].min(x),
                    rect[1].min(y),
                    rect[2].max(x),
                    rect[3].max(y),
                ];
            }
            // A box in front of the camera projects inside the hull of its corners; the margin
            // is for rounding.
            let margin = 1e-6 * (1.0 + rect[2].abs().max(rect[3].abs()));
            for (t, b) in grid.tile_bounds.iter().enumerate() {
                if b[0] <= rect[2] + margin
                    && b[2] >= rect[0] - margin
                    && b[1] <= rect[3] + margin
                    && b[3] >= rect[1] - margin
                {
                    hit.dirty[t] = true;
                    hit.objects[t] |= bit;
                }
            }
        }
        let mut dirty = Self::none(grid.width, grid.height);
        dirty.objects = hit.objects.clone();
        for r in 0..hit.rows {
            for c in 0..hit.cols {
                if hit.dirty[r * hit.cols + c] {
                    for rr in r.saturating_sub(1)..(r + 2).min(hit.rows) {
                        for cc in c.saturating_sub(1)..(c + 2).min(hit.cols) {
                            dirty.dirty[rr * hit.cols + cc] = true;
                        }
                    }
                }
            }
        }
        Some(dirty)
    }
}

/// What the camera sees of a scene's background (the chamber's sheet, bores, bowl and divider,
/// or a calibration wall) from one pose, before defocus and noise: frames from that pose trace
/// only the tiles their moving objects may cover (`render_over`). A view traced at a pose gives
/// frames the same to the last bit as frames traced whole; a view `resampled` for a pan or tilt
/// of the head (a rotation about the camera's centre, which moves no surface in the rays'
/// directions) looks the traced one up along the turned rays, and the tiles whose rays leave it
/// are traced with the objects.
pub struct StaticView {
    /// Everything besides the pose the view depends on, bit for bit.
    key: Vec<u64>,
    camera_from_world: Pose,
    /// Per pixel, the background's radiance times the vignetting, as frames start from it.
    image: Vec<f32>,
    /// Per pixel, the vignetting factor (one camera's views share it).
    vignette: std::sync::Arc<Vec<f32>>,
    /// A traced view's radiance before vignetting, per pixel: what a resampled view looks up.
    radiance: Option<Vec<f64>>,
    /// Per tile, whether the view has no background there (a resampled view's rays left the
    /// traced one): frames trace it.
    missing: Vec<bool>,
}

impl StaticView {
    /// The background of `scene` traced from `camera_from_world` under `lighting`.
    pub fn trace(
        scene: &Scene,
        grid: &RayGrid,
        camera_from_world: &Pose,
        spec: &RenderSpec,
        lighting: &Lighting,
        scratch: &mut Scratch,
    ) -> Self {
        let background = scene.background_only();
        let (w, h) = (grid.width, grid.height);
        let all = Tiles::all(w, h);
        let scratch = scratch.sized(w, h);
        trace_tiles(
            &background,
            grid,
            camera_from_world,
            spec,
            lighting,
            &all,
            None,
            scratch,
        );
        let vignette = std::sync::Arc::new(vignetting(grid, spec));
        let mut image = vec![0.0; w * h];
        vignetted(
            &scratch.radiance,
            &vignette,
            &all,
            &scratch.kinds,
            w,
            &mut image,
        );
        Self {
            key: view_key(&background, grid, spec, lighting),
            camera_from_world: *camera_from_world,
            image,
            vignette,
            radiance: Some(scratch.radiance.clone()),
            missing: vec![false; all.dirty.len()],
        }
    }

    /// Whether frames of `scene` from `camera_from_world` under `lighting` see this view.
    pub fn fits(
        &self,
        scene: &Scene,
        grid: &RayGrid,
        camera_from_world: &Pose,
        spec: &RenderSpec,
        lighting: &Lighting,
    ) -> bool {
        self.camera_from_world == *camera_from_world && self.sees(scene, grid, spec, lighting)
    }

    /// Whether this view is of `scene`'s background under `lighting`, from whatever pose.
    pub fn sees(
        &self,
        scene: &Scene,
        grid: &RayGrid,
        spec: &RenderSpec,
        lighting: &Lighting,
    ) -> bool {
        self.key == view_key(scene, grid, spec, lighting)
    }

    /// This traced view turned to `camera_from_world`, a pose with the same centre (the head
    /// panned or tilted; `None` otherwise or when the view is itself resampled): each pixel's
    /// background is the traced radiance bilinearly interpolated where its ray meets the
    /// traced image. The share of tiles left `missing` is the second value.
    pub fn resampled(
        &self,
        camera: &CameraModel,
        grid: &RayGrid,
        camera_from_world: &Pose,
    ) -> Option<(Self, f64)> {
        let radiance = self.radiance.as_ref()?;
        let centre = |p: &Pose| p.inverse().translation;
        if (centre(&self.camera_from_world) - centre(camera_from_world)).norm() > 1e-6 {
            return None;
        }
        let (w, h) = (grid.width, grid.height);
        // Rays of the new pose in the traced pose's camera frame.
        let traced_from_new =
            self.camera_from_world.rotation * camera_from_world.rotation.inverse();
        let cols = w.div_ceil(TILE_PX);
        let mut image = vec![0.0f32; w * h];
        let missing_pixels: Vec<Vec<usize>> = {
            let mut bands: Vec<Vec<usize>> = Vec::new();
            let lists = std::sync::Mutex::new(&mut bands);
            parallel_bands(&mut image, TILE_PX * w, |band, out| {
                let mut missing = Vec::new();
                for (k, out) in out.iter_mut().enumerate() {
                    let (i, j) = (k % w, band * TILE_PX + k / w);
                    let ray = traced_from_new * grid.ray(i, j, 0.5, 0.5);
                    let inside = |p: &nalgebra::Point2<f64>| {
                        p.x >= 0.0 && p.y >= 0.0 && p.x <= (w - 1) as f64 && p.y <= (h - 1) as f64
                    };
                    let Some(p) = camera.project(&ray).ok().filter(inside) else {
                        missing.push((j / TILE_PX) * cols + i / TILE_PX);
                        continue;
                    };
                    let (i0, j0) = ((p.x as usize).min(w - 2), (p.y as usize).min(h - 2));
                    let (fx, fy) = (p.x - i0 as f64, p.y - j0 as f64);
                    let at = |i: usize, j: usize| radiance[j * w + i];
                    let value = (at(i0, j0) * (1.0 - fx) + at(i0 + 1, j0) * fx) * (1.0 - fy)
                        + (at(i0, j0 + 1) * (1.0 - fx) + at(i0 + 1, j0 + 1) * fx) * fy;
                    *out = (value * f64::from(self.vignette[j * w + i])) as f32;
                }
                lists
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(missing);
            });
            bands
        };
        let mut missing = vec![false; self.missing.len()];
        for t in missing_pixels.into_iter().flatten() {
            missing[t] = true;
        }
        let share = missing.iter().filter(|&&m| m).count() as f64 / missing.len() as f64;
        let view = Self {
            key: self.key.clone(),
            camera_from_world: *camera_from_world,
            image,
            vignette: std::sync::Arc::clone(&self.vignette),
            radiance: None,
            missing,
        };
        Some((view, share))
    }
}

/// Everything a view's pixels depend on besides the pose, bit for bit: the lamp, the sampling,
/// the rays, the background.
fn view_key(scene: &Scene, grid: &RayGrid, spec: &RenderSpec, lighting: &Lighting) -> Vec<u64> {
    let mut key: Vec<u64> = lighting.lamp.iter().map(|v| v.to_bits()).collect();
    key.extend([
        lighting.ambient.to_bits(),
        lighting.reference_mm.to_bits(),
        spec.vignetting.to_bits(),
    ]);
    key.extend([
        spec.edge_samples as u64,
        spec.marker_edge_samples as u64,
        grid.width as u64,
        grid.height as u64,
    ]);
    key.extend(
        grid.rays
            .iter()
            .step_by(4099)
            .flat_map(|r| [r[0].to_bits(), r[1].to_bits()]),
    );
    key.push(scene.background_key());
    key
}

/// Every pixel's vignetting factor, row-major.
fn vignetting(grid: &RayGrid, spec: &RenderSpec) -> Vec<f32> {
    let mut out = vec![0.0f32; grid.width * grid.height];
    parallel_bands(&mut out, grid.width, |j, row| {
        for (i, out) in row.iter_mut().enumerate() {
            let cos = 1.0 / grid.ray(i, j, 0.5, 0.5).norm();
            *out = cos.powf(4.0 * spec.vignetting) as f32;
        }
    });
    out
}

/// The traced pixels of `tiles` (those not `KEPT` from a view): radiance times vignetting,
/// into `image` (one product for a frame traced whole and one over a view, so the two agree to
/// the bit).
fn vignetted(
    radiance: &[f64],
    vignette: &[f32],
    tiles: &Tiles,
    kinds: &[u8],
    w: usize,
    image: &mut [f32],
) {
    parallel_bands(image, w, |j, row| {
        for t in tiles.in_row(j) {
            let span = t * TILE_PX..((t + 1) * TILE_PX).min(w);
            for (i, pixel) in span.clone().zip(&mut row[span]) {
                let k = j * w + i;
                if kinds[k] != KEPT {
                    *pixel = (radiance[k] * f64::from(vignette[k])) as f32;
                }
            }
        }
    });
}

/// Renders `scene` seen from `camera_from_world`. `noise_key` seeds this frame's noise.
pub fn render(
    scene: &Scene,
    grid: &RayGrid,
    camera_from_world: &Pose,
    spec: &RenderSpec,
    lighting: &Lighting,
    noise_key: u64,
) -> Frame {
    let (w, h) = (grid.width, grid.height);
    let all = Tiles::all(w, h);
    let mut scratch = Scratch::default();
    let scratch = scratch.sized(w, h);
    trace_tiles(
        scene,
        grid,
        camera_from_world,
        spec,
        lighting,
        &all,
        None,
        scratch,
    );
    vignetted(
        &scratch.radiance,
        &vignetting(grid, spec),
        &all,
        &scratch.kinds,
        w,
        &mut scratch.image,
    );
    finish(scratch, w, h, spec, noise_key)
}

/// `render` over `view` (which must `fit`): only the tiles the scene's objects may cover, and
/// those the view lacks, are traced; the rest is the view's.
#[allow(clippy::too_many_arguments)]
pub fn render_over(
    view: &StaticView,
    scene: &Scene,
    grid: &RayGrid,
    camera_from_world: &Pose,
    spec: &RenderSpec,
    lighting: &Lighting,
    noise_key: u64,
    scratch: &mut Scratch,
) -> Frame {
    let Some(mut tiles) = Tiles::of_objects(scene, grid, camera_from_world) else {
        return render(scene, grid, camera_from_world, spec, lighting, noise_key);
    };
    for (dirty, missing) in tiles.dirty.iter_mut().zip(&view.missing) {
        *dirty |= missing;
    }
    let (w, h) = (grid.width, grid.height);
    let scratch = scratch.sized(w, h);
    trace_tiles(
        scene,
        grid,
        camera_from_world,
        spec,
        lighting,
        &tiles,
        Some(&view.missing),
        scratch,
    );
    scratch.image.copy_from_slice(&view.image);
    vignetted(
        &scratch.radiance,
        &view.vignette,
        &tiles,
        &scratch.kinds,
        w,
        &mut scratch.image,
    );
    finish(scratch, w, h, spec, noise_key)
}

/// Traces the pixels of `tiles` into the scratch's `radiance` (the rest is left as it is):
/// every corner of a traced pixel once, then each traced pixel's kind, then its value, a pixel
/// that straddles an edge supersampled. With `view_lacks` (per tile, whether the view under the
/// frame lacks the background there) a pixel whose corners see only the background is `KEPT`
/// from the view where it has it.
#[allow(clippy::too_many_arguments)]
fn trace_tiles(
    scene: &Scene,
    grid: &RayGrid,
    camera_from_world: &Pose,
    spec: &RenderSpec,
    lighting: &Lighting,
    tiles: &Tiles,
    view_lacks: Option<&[bool]>,
    scratch: &mut Scratch,
) {
    if tiles.count() == 0 {
        return;
    }
    let (w, h) = (grid.width, grid.height);
    let world_from_camera = camera_from_world.inverse();
    let origin = Point3::from(world_from_camera.translation);
    let rot = world_from_camera.rotation;
    // A ray through a tile meets none of the objects whose boxes miss the tile's rays.
    let trace = |ray_cam: &Vector3<f64>, among: u64| {
        let hit = scene.trace_among(&origin, &(rot * ray_cam), among);
        (hit.id, lighting.radiance(&hit, &origin))
    };
    // Every traced pixel's corners once, a row of corners at a time.
    parallel_band_pairs(
        &mut scratch.ids,
        &mut scratch.corner_radiance,
        w + 1,
        |j, ids, values| {
            // Corner row j bounds pixel rows j - 1 and j; a tile's corners are one more than its
            // pixels, shared with the next tile.
            let mut traced = vec![false; w + 1];
            for row in [j.saturating_sub(1), j.min(h - 1)] {
                for t in tiles.in_row(row) {
                    traced[t * TILE_PX..((t + 1) * TILE_PX).min(w) + 1].fill(true);
                }
            }
            for (i, _) in traced.iter().enumerate().filter(|(_, t)| **t) {
                let [x, y] = grid.corner(i, j);
                (ids[i], values[i]) = trace(&Vector3::new(x, y, 1.0), tiles.objects_at(i, j));
            }
        },
    );
    let (ids, corner_radiance) = (&scratch.ids, &scratch.corner_radiance);
    let corner_id = |i: usize, j: usize| ids[j * (w + 1) + i];
    // A pixel a cell's corner may poke into is sampled too, though its corners see one surface.
    let pokes = poked_pixels(scene, grid, camera_from_world);
    let poke_at = |i: usize, j: usize| {
        pokes
            .binary_search_by_key(&(j * w + i), |p| p.0)
            .map_or(0, |k| pokes[k].1)
    };
    let cols = w.div_ceil(TILE_PX);
    parallel_bands(&mut scratch.kinds, w, |j, kinds| {
        for t in tiles.in_row(j) {
            let view_has = view_lacks.is_some_and(|lacks| !lacks[(j / TILE_PX) * cols + t]);
            let span = t * TILE_PX..((t + 1) * TILE_PX).min(w);
            for (i, kind) in span.clone().zip(&mut kinds[span]) {
                let c = [
                    corner_id(i, j),
                    corner_id(i + 1, j),
                    corner_id(i, j + 1),
                    corner_id(i + 1, j + 1),
                ];
                let poke = poke_at(i, j);
                let background = poke == 0 && c.iter().all(|k| is_background(*k));
                let one_surface = c.iter().all(|k| *k == c[0]);
                *kind = if background && view_has {
                    KEPT
                } else if one_surface {
                    poke
                } else if background {
                    BACKGROUND_EDGE
                } else if c.iter().any(|k| class_of(*k) & MARKER_CLASS != 0) {
                    MARKER_EDGE
                } else {
                    EDGE.max(poke)
                };
            }
        }
    });
    let kinds = &scratch.kinds;
    let corner_value = |i: usize, j: usize| corner_radiance[j * (w + 1) + i];
    parallel_bands(&mut scratch.radiance, w, |j, out| {
        for t in tiles.in_row(j) {
            for i in t * TILE_PX..((t + 1) * TILE_PX).min(w) {
                let kind = kinds[j * w + i];
                let (n, among) = match kind {
                    KEPT => continue,
                    FLAT => {
                        out[i] = (corner_value(i, j)
                            + corner_value(i + 1, j)
                            + corner_value(i, j + 1)
                            + corner_value(i + 1, j + 1))
                            / 4.0;
                        continue;
                    }
                    MARKER_EDGE => (spec.marker_edge_samples, tiles.objects_at(i, j)),
                    BACKGROUND_EDGE => (spec.edge_samples, 0),
                    _ => (spec.edge_samples, tiles.objects_at(i, j)),
                };
                let n = n as usize;
                let mut sum = 0.0;
                for sj in 0..n {
                    for si in 0..n {
                        // An n-rooks grid: n² distinct offsets along each axis, so even an
                        // axis-aligned edge is resolved to 1/n² of a pixel.
                        let (fi, fj, nf) = (si as f64, sj as f64, n as f64);
                        let (u, v) = ((fi + (fj + 0.5) / nf) / nf, (fj + (fi + 0.5) / nf) / nf);
                        sum += trace(&grid.ray(i, j, u, v), among).1;
                    }
                }
                out[i] = sum / (n * n) as f64;
            }
        }
    });
}

/// The pixels a cell's corner of `scene`'s textured plates (`Scene::colour_vertices`) may
/// lie in, with their kind (2 on a marker, 1 elsewhere), sorted by pixel: the pixel each corner
/// projects into and the eight around it (the rays across a pixel are interpolated, so where a
/// corner lands in the traced image can differ from its projection by a hair).
fn poked_pixels(scene: &Scene, grid: &RayGrid, camera_from_world: &Pose) -> Vec<(usize, u8)> {
    let (w, h) = (grid.width as isize, grid.height as isize);
    let mut pokes: Vec<(usize, u8)> = Vec::new();
    for (point, marker) in scene.colour_vertices() {
        let p = camera_from_world.transform(&point);
        let Ok(px) = grid.camera.project(&p) else {
            continue;
        };
        let (i0, j0) = (px.x.round() as isize, px.y.round() as isize);
        for j in j0 - 1..=j0 + 1 {
            for i in i0 - 1..=i0 + 1 {
                if i >= 0 && j >= 0 && i < w && j < h {
                    pokes.push(((j * w + i) as usize, if marker { 2 } else { 1 }));
                }
            }
        }
    }
    // One entry per pixel, the marker's kind first.
    pokes.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)));
    pokes.dedup_by_key(|p| p.0);
    pokes
}

/// Defocus, exposure, shot and read noise: the pixels of the scratch's traced `image`.
fn finish(scratch: &mut Scratch, w: usize, h: usize, spec: &RenderSpec, noise_key: u64) -> Frame {
    let gain = (FULL_SCALE_DN * spec.exposure) as f32;
    let (read2, shot) = (
        (spec.read_noise_dn * spec.read_noise_dn) as f32,
        spec.shot_noise_gain as f32,
    );
    let normal = crate::rng::standard_normal_table();
    let ideal = spec.ideal;
    let to_level = |k: usize, value: f32| {
        let signal = value * gain;
        let noisy = if ideal {
            signal
        } else {
            let sigma = (read2 + shot * signal.max(0.0)).sqrt();
            signal
                + sigma
                    * normal.draw(crate::rng::mix(
                        noise_key ^ (k as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93),
                    ))
        };
        // Rounded to the nearest level; `as` saturates at 0 and 255.
        (noisy + 0.5) as u8
    };
    let mut pixels = vec![0u8; w * h];
    if !ideal && spec.defocus_sigma_px > 0.0 {
        let kernel = gaussian_kernel(spec.defocus_sigma_px);
        blur_rows(&scratch.image, w, &kernel, &mut scratch.rows_blurred);
        let rows_blurred = &scratch.rows_blurred;
        parallel_bands(&mut pixels, w, |j, out| {
            let mut column = vec![0.0f32; w];
            blur_column_into(rows_blurred, w, h, j, &kernel, &mut column);
            for (i, (out, value)) in out.iter_mut().zip(&column).enumerate() {
                *out = to_level(j * w + i, *value);
            }
        });
    } else {
        let image = &scratch.image;
        parallel_bands(&mut pixels, w, |j, out| {
            for (i, out) in out.iter_mut().enumerate() {
                *out = to_level(j * w + i, image[j * w + i]);
            }
        });
    }
    Frame {
        width: w,
        height: h,
        pixels,
    }
}

/// Runs `f(band, slice)` for every band of `band_len` items of `data` on all cores (the
/// robot's bands cost more: the pool's threads take bands as they go).
fn parallel_bands<T: Send>(data: &mut [T], band_len: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    use rayon::prelude::*;
    data.par_chunks_mut(band_len.max(1))
        .enumerate()
        .for_each(|(band, slice)| f(band, slice));
}

/// `parallel_bands` over two slices of one length at once, band by band.
fn parallel_band_pairs<A: Send, B: Send>(
    a: &mut [A],
    b: &mut [B],
    band_len: usize,
    f: impl Fn(usize, &mut [A], &mut [B]) + Sync,
) {
    use rayon::prelude::*;
    assert_eq!(a.len(), b.len(), "paired bands");
    let band_len = band_len.max(1);
    a.par_chunks_mut(band_len)
        .zip(b.par_chunks_mut(band_len))
        .enumerate()
        .for_each(|(band, (a, b))| f(band, a, b));
}

/// A normalised Gaussian kernel of `sigma` px, out to 3 sigma.
fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let radius = (3.0 * sigma).ceil() as usize;
    let mut kernel: Vec<f32> = (0..=2 * radius)
        .map(|k| (-((k as f64 - radius as f64).powi(2)) / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let total: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= total);
    kernel
}

/// `image` blurred along its rows into `out`, edges clamped.
fn blur_rows(image: &[f32], w: usize, kernel: &[f32], out: &mut [f32]) {
    let radius = kernel.len() / 2;
    parallel_bands(out, w, |j, out| {
        let row = &image[j * w..(j + 1) * w];
        // The row padded by its edge values, then each tap over the whole row at once.
        let mut padded = vec![0.0f32; w + 2 * radius];
        padded[..radius].fill(row[0]);
        padded[radius..radius + w].copy_from_slice(row);
        padded[radius + w..].fill(row[w - 1]);
        out.fill(0.0);
        for (t, k) in kernel.iter().enumerate() {
            for (o, p) in out.iter_mut().zip(&padded[t..t + w]) {
                *o += k * p;
            }
        }
    });
}

/// Row `j` of `rows_blurred` blurred down its columns into `out`, edges clamped.
fn blur_column_into(
    rows_blurred: &[f32],
    w: usize,
    h: usize,
    j: usize,
    kernel: &[f32],
    out: &mut [f32],
) {
    let radius = kernel.len() / 2;
    out.fill(0.0);
    for (t, k) in kernel.iter().enumerate() {
        let source = (j + t).saturating_sub(radius).min(h - 1);
        for (o, p) in out
            .iter_mut()
            .zip(&rows_blurred[source * w..(source + 1) * w])
        {
            *o += k * p;
        }
    }
}

/// Separable Gaussian blur with edge clamping.
pub fn gaussian_blur(image: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    let kernel = gaussian_kernel(sigma);
    let mut rows = vec![0.0f32; w * h];
    blur_rows(image, w, &kernel, &mut rows);
    let mut out = vec![0.0f32; w * h];
    parallel_bands(&mut out, w, |j, out| {
        blur_column_into(&rows, w, h, j, &kernel, out)
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Background, Plate, Texture};
    use sgloc_geometry::Distortion;

    /// A black half-plane on white, straight below a distortion-free camera: the rendered edge
    /// sits where the geometry puts it, to a small fraction of a pixel.
    #[test]
    fn supersampled_edges_land_where_the_geometry_puts_them() {
        let camera = CameraModel::new(500.0, 500.0, 31.5, 23.5, Distortion::default(), 64, 48);
        let grid = RayGrid::new(&camera).unwrap();
        // Edge at x = 3.3 mm on a plane 1000 mm away: pixel 31.5 + 1.65 = 33.15.
        let plate = Plate {
            centre: Point3::new(3.3 + 500.0, 0.0, 1000.0),
            x: Vector3::x(),
            y: -Vector3::y(),
            normal: -Vector3::z(),
            half_mm: [500.0, 500.0],
            round: false,
            texture: Texture::Uniform(0.0),
            class: 16,
            object: 0,
        };
        let scene = Scene::new(
            vec![plate],
            vec![],
            Background::Wall {
                albedo: 1.0,
                distance_mm: 2000.0,
            },
        );
        let spec = RenderSpec {
            ideal: true,
            edge_samples: 16,
            vignetting: 0.0,
            exposure: 1.0,
            ..RenderSpec::default()
        };
        let lighting = Lighting {
            lamp: Point3::origin(),
            ambient: 0.0,
            reference_mm: 2000.0,
        };
        let pose = Pose {
            rotation: nalgebra::Rotation3::identity(),
            translation: Vector3::zeros(),
        };
        let frame = render(&scene, &grid, &pose, &spec, &lighting, 1);
        // Sum of brightness along row 24 = number of white pixels + the edge's fraction.
        let row: Vec<f64> = (0..64).map(|i| frame.pixels[24 * 64 + i] as f64).collect();
        let white = row.iter().sum::<f64>() / row[0];
        let edge_px = white - 0.5; // white covers pixels -0.5 .. edge
        assert!((edge_px - 33.15).abs() < 0.02, "edge at {edge_px}");
    }

    #[test]
    fn blur_keeps_the_mean_and_rows_keep_their_order() {
        let image: Vec<f32> = (0..100).map(|k| (k % 7) as f32).collect();
        let blurred = gaussian_blur(&image, 10, 10, 1.0);
        let (a, b): (f32, f32) = (image.iter().sum(), blurred.iter().sum());
        assert!((a - b).abs() / a < 0.05);
        assert_eq!(
            parallel_rows(37, |r| r * 2),
            (0..37).map(|r| r * 2).collect::<Vec<_>>()
        );
    }
}
