//! Image formation: a ray per pixel corner through the true camera model (with distortion); a
//! pixel whose four corners see one surface takes their mean, a pixel that straddles an edge
//! is supersampled on a regular grid (more densely on markers), so edges land to a small
//! fraction of a pixel. Then lamp falloff and vignetting, defocus blur, shot and read noise.
//! Deterministic for a seed and parallel over rows. A frame from a camera pose whose background
//! was traced before (`StaticView`) traces only the tiles its moving objects may cover.

use crate::rng::{gauss_from, hash};
use crate::scenario::RenderSpec;
use crate::scene::{class_of, Scene, MARKER_CLASS};
use anyhow::Result;
use nalgebra::{Point2, Point3, Vector3};
use sgloc_geometry::pose::Pose;
use sgloc_geometry::CameraModel;

/// Camera-frame rays (z = 1) through every pixel corner, computed once per camera model
/// (undistortion is the costly part and does not change between frames).
#[derive(Debug, Clone)]
pub struct RayGrid {
    pub width: usize,
    pub height: usize,
    /// (width + 1) x (height + 1) corners, row-major; corner (i, j) is at pixel (i − ½, j − ½).
    rays: Vec<[f64; 2]>,
    /// Per `TILE_PX` tile, row-major: the box [x min, y min, x max, y max] of its corners' rays
    /// (every ray through the tile is inside it: a pixel's rays are blends of its corners').
    tile_bounds: Vec<[f64; 4]>,
}

impl RayGrid {
    /// Whether `camera` can be traced, on a coarse grid of pixel corners and the image's
    /// border (where a distortion model fails first), without building the grid.
    pub fn check(camera: &CameraModel) -> Result<()> {
        let (width, height) = (camera.width_px as usize, camera.height_px as usize);
        let step = 32;
        let xs: Vec<usize> = (0..=width).step_by(step).chain([width]).collect();
        let ys: Vec<usize> = (0..=height).step_by(step).chain([height]).collect();
        for &j in &ys {
            for &i in &xs {
                let px = Point2::new(i as f64 - 0.5, j as f64 - 0.5);
                camera.normalize(&px).map_err(|e| anyhow::anyhow!("camera model: corner row {j}: {e}"))?;
            }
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
        let mut tile_bounds = vec![[f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY]; cols * tile_rows];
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
        Ok(Self { width, height, rays, tile_bounds })
    }

    fn corner(&self, i: usize, j: usize) -> [f64; 2] {
        self.rays[j * (self.width + 1) + i]
    }

    /// The camera-frame ray at (u, v) within pixel (i, j), u, v in [0, 1], bilinear between its
    /// corners (the distortion is smooth over a pixel).
    fn ray(&self, i: usize, j: usize, u: f64, v: f64) -> Vector3<f64> {
        let (a, b, c, d) = (self.corner(i, j), self.corner(i + 1, j), self.corner(i, j + 1), self.corner(i + 1, j + 1));
        let lerp = |k: usize| (a[k] * (1.0 - u) + b[k] * u) * (1.0 - v) + (c[k] * (1.0 - u) + d[k] * u) * v;
        Vector3::new(lerp(0), lerp(1), 1.0)
    }
}

/// Runs `f(row)` for every row on all cores, in row order.
pub fn parallel_rows<T: Send>(rows: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(rows.max(1));
    let mut out: Vec<Option<T>> = (0..rows).map(|_| None).collect();
    let chunk = 8;
    std::thread::scope(|scope| {
        let f = &f;
        let slots: Vec<&mut [Option<T>]> = out.chunks_mut(chunk).collect();
        // Per thread: (band number, that band's rows).
        type Bands<'a, T> = Vec<(usize, &'a mut [Option<T>])>;
        let mut per_thread: Vec<Bands<T>> = (0..threads).map(|_| Vec::new()).collect();
        // Interleaved bands balance the cost (the robot is in a few bands only).
        for (band, slot) in slots.into_iter().enumerate() {
            per_thread[band % threads].push((band, slot));
        }
        for bands in per_thread {
            scope.spawn(move || {
                for (band, slot) in bands {
                    for (k, cell) in slot.iter_mut().enumerate() {
                        *cell = Some(f(band * chunk + k));
                    }
                }
            });
        }
    });
    out.into_iter().map(|v| v.expect("every row rendered")).collect()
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
    fn radiance(&self, albedo: f32, point: &Point3<f64>, normal: &Vector3<f64>) -> f64 {
        let to_lamp = self.lamp - point;
        let d2 = to_lamp.norm_squared();
        let cos = (normal.dot(&to_lamp) / d2.sqrt()).max(0.0);
        albedo as f64 * (cos * self.reference_mm * self.reference_mm / d2 + self.ambient)
    }
}

/// Grey level of radiance 1 at exposure 1.
const FULL_SCALE_DN: f64 = 200.0;

/// One rendered frame, 8-bit grey, row-major, `width` bytes a row.
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

/// Side of the square tiles in which a frame's moving objects are traced again over a
/// `StaticView` (16 px: a 2560x1440 frame has 14,400).
const TILE_PX: usize = 16;

/// What the traced pixels of a frame are made of: every traced pixel corner's surface id and
/// radiance, each traced pixel's kind (0 flat, 1 straddles an edge, 2 straddles a marker's
/// edge). Zeroed and full size, so pages no tile touches are never paid for.
struct Corners {
    ids: Vec<u64>,
    radiance: Vec<f64>,
    kinds: Vec<u8>,
}

impl Corners {
    fn new(w: usize, h: usize) -> Self {
        Self { ids: vec![0; (w + 1) * (h + 1)], radiance: vec![0.0; (w + 1) * (h + 1)], kinds: vec![0; w * h] }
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
        Self { cols, rows, dirty: vec![false; cols * rows], objects: vec![u64::MAX; cols * rows] }
    }

    fn all(w: usize, h: usize) -> Self {
        let mut tiles = Self::none(w, h);
        tiles.dirty.fill(true);
        tiles
    }

    /// The objects a ray through pixel (i, j), or through pixel corner (i, j), may meet.
    fn objects_at(&self, i: usize, j: usize) -> u64 {
        self.objects[(j / TILE_PX).min(self.rows - 1) * self.cols + (i / TILE_PX).min(self.cols - 1)]
    }

    /// Whether pixel (i, j) is traced (coordinates past the image are clamped to it).
    fn pixel(&self, i: usize, j: usize) -> bool {
        self.dirty[(j / TILE_PX).min(self.rows - 1) * self.cols + (i / TILE_PX).min(self.cols - 1)]
    }

    /// Whether pixel corner (i, j) is traced: a corner of a traced pixel.
    fn corner(&self, i: usize, j: usize) -> bool {
        let (i0, j0) = (i.saturating_sub(1), j.saturating_sub(1));
        self.pixel(i0, j0) || self.pixel(i, j0) || self.pixel(i0, j) || self.pixel(i, j)
    }

    fn any_in_rows(&self, tile_rows: std::ops::RangeInclusive<usize>) -> bool {
        tile_rows.filter(|&r| r < self.rows).any(|r| self.dirty[r * self.cols..(r + 1) * self.cols].iter().any(|&d| d))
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
            let mut rect = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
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
                rect = [rect[0].min(x), rect[1].min(y), rect[2].max(x), rect[3].max(y)];
            }
            // A box in front of the camera projects inside the hull of its corners; the margin
            // is for rounding.
            let margin = 1e-6 * (1.0 + rect[2].abs().max(rect[3].abs()));
            for (t, b) in grid.tile_bounds.iter().enumerate() {
                if b[0] <= rect[2] + margin && b[2] >= rect[0] - margin && b[1] <= rect[3] + margin && b[3] >= rect[1] - margin {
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
/// or a calibration wall) from one pose, traced once, before vignetting: frames from that pose
/// trace only the tiles their moving objects may cover (`render_over`) and come out the same
/// to the last bit as frames traced whole.
pub struct StaticView {
    /// Everything besides the pose the view depends on, bit for bit.
    key: Vec<u64>,
    camera_from_world: Pose,
    /// Per pixel, the background's radiance (the supersampled mean), before vignetting.
    radiance: Vec<f64>,
    /// Per pixel, the vignetting factor.
    vignette: Vec<f64>,
}

impl StaticView {
    /// The background of `scene` traced from `camera_from_world` under `lighting`.
    pub fn trace(scene: &Scene, grid: &RayGrid, camera_from_world: &Pose, spec: &RenderSpec, lighting: &Lighting) -> Self {
        let background = scene.background_only();
        let (w, h) = (grid.width, grid.height);
        let mut radiance = vec![0.0; w * h];
        trace_tiles(&background, grid, camera_from_world, spec, lighting, &Tiles::all(w, h), &mut radiance);
        Self {
            key: view_key(&background, grid, spec, lighting),
            camera_from_world: *camera_from_world,
            radiance,
            vignette: vignetting(grid, spec),
        }
    }

    /// Whether frames of `scene` from `camera_from_world` under `lighting` see this view.
    pub fn fits(&self, scene: &Scene, grid: &RayGrid, camera_from_world: &Pose, spec: &RenderSpec, lighting: &Lighting) -> bool {
        self.camera_from_world == *camera_from_world && self.key == view_key(scene, grid, spec, lighting)
    }
}

/// Everything a view's pixels depend on besides the pose, bit for bit: the lamp, the sampling,
/// the rays, the background.
fn view_key(scene: &Scene, grid: &RayGrid, spec: &RenderSpec, lighting: &Lighting) -> Vec<u64> {
    let mut key: Vec<u64> = lighting.lamp.iter().map(|v| v.to_bits()).collect();
    key.extend([lighting.ambient.to_bits(), lighting.reference_mm.to_bits(), spec.vignetting.to_bits()]);
    key.extend([spec.edge_samples as u64, spec.marker_edge_samples as u64, grid.width as u64, grid.height as u64]);
    key.extend(grid.rays.iter().step_by(4099).flat_map(|r| [r[0].to_bits(), r[1].to_bits()]));
    key.push(scene.background_key());
    key
}

/// Every pixel's vignetting factor, row-major.
fn vignetting(grid: &RayGrid, spec: &RenderSpec) -> Vec<f64> {
    let rows = parallel_rows(grid.height, |j| {
        (0..grid.width)
            .map(|i| {
                let cos = 1.0 / grid.ray(i, j, 0.5, 0.5).norm();
                cos.powf(4.0 * spec.vignetting)
            })
            .collect::<Vec<_>>()
    });
    rows.into_iter().flatten().collect()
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
    let mut radiance = vec![0.0; w * h];
    trace_tiles(scene, grid, camera_from_world, spec, lighting, &Tiles::all(w, h), &mut radiance);
    finish(&radiance, &vignetting(grid, spec), w, h, spec, noise_key)
}

/// `render` over `view` (which must `fit`): only the tiles the scene's objects may cover are
/// traced, the rest is the view's; the same pixels as `render`.
pub fn render_over(
    view: &StaticView,
    scene: &Scene,
    grid: &RayGrid,
    camera_from_world: &Pose,
    spec: &RenderSpec,
    lighting: &Lighting,
    noise_key: u64,
) -> Frame {
    let Some(tiles) = Tiles::of_objects(scene, grid, camera_from_world) else {
        return render(scene, grid, camera_from_world, spec, lighting, noise_key);
    };
    let mut radiance = view.radiance.clone();
    trace_tiles(scene, grid, camera_from_world, spec, lighting, &tiles, &mut radiance);
    finish(&radiance, &view.vignette, grid.width, grid.height, spec, noise_key)
}

/// Traces the pixels of `tiles` into `radiance` (the rest is left as it is): every corner of a
/// traced pixel once, then each traced pixel's kind, then its value, a pixel that straddles an
/// edge supersampled.
fn trace_tiles(
    scene: &Scene,
    grid: &RayGrid,
    camera_from_world: &Pose,
    spec: &RenderSpec,
    lighting: &Lighting,
    tiles: &Tiles,
    radiance: &mut [f64],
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
        (hit.id, lighting.radiance(hit.albedo, &hit.point, &hit.normal))
    };
    let mut c = Corners::new(w, h);
    // Every traced pixel's corners once, in bands of corner rows (each band owns its rows).
    let band_rows = |band: usize| band.saturating_mul(TILE_PX).saturating_sub(1) / TILE_PX..=band + 1;
    parallel_band_pairs(&mut c.ids, &mut c.radiance, TILE_PX * (w + 1), |band, ids, values| {
        if !tiles.any_in_rows(band_rows(band)) {
            return;
        }
        for (k, (id, value)) in ids.iter_mut().zip(values.iter_mut()).enumerate() {
            let (i, j) = (k % (w + 1), band * TILE_PX + k / (w + 1));
            if tiles.corner(i, j) {
                let [x, y] = grid.corner(i, j);
                (*id, *value) = trace(&Vector3::new(x, y, 1.0), tiles.objects_at(i, j));
            }
        }
    });
    let (ids, corner_radiance) = (&c.ids, &c.radiance);
    let corner_id = |i: usize, j: usize| ids[j * (w + 1) + i];
    parallel_bands(&mut c.kinds, TILE_PX * w, |band, kinds| {
        if !tiles.any_in_rows(band..=band) {
            return;
        }
        for (k, kind) in kinds.iter_mut().enumerate() {
            let (i, j) = (k % w, band * TILE_PX + k / w);
            if !tiles.pixel(i, j) {
                continue;
            }
            let c = [corner_id(i, j), corner_id(i + 1, j), corner_id(i, j + 1), corner_id(i + 1, j + 1)];
            *kind = if c.iter().all(|k| *k == c[0]) {
                0
            } else if c.iter().any(|k| class_of(*k) & MARKER_CLASS != 0) {
                2
            } else {
                1
            };
        }
    });
    let kinds = &c.kinds;
    let corner_value = |i: usize, j: usize| corner_radiance[j * (w + 1) + i];
    parallel_bands(radiance, TILE_PX * w, |band, out| {
        if !tiles.any_in_rows(band..=band) {
            return;
        }
        for (k, out) in out.iter_mut().enumerate() {
            let (i, j) = (k % w, band * TILE_PX + k / w);
            if !tiles.pixel(i, j) {
                continue;
            }
            // Next to a marker's edge a pixel is sampled too: a marker's corner can poke into
            // a pixel without covering any of its corners. (Untraced neighbours are
            // background, never a marker's edge.)
            let near_marker = (j.saturating_sub(1)..(j + 2).min(h))
                .any(|jj| (i.saturating_sub(1)..(i + 2).min(w)).any(|ii| tiles.pixel(ii, jj) && kinds[jj * w + ii] == 2));
            *out = if kinds[j * w + i] == 0 && !near_marker {
                (corner_value(i, j) + corner_value(i + 1, j) + corner_value(i, j + 1) + corner_value(i + 1, j + 1)) / 4.0
            } else {
                let n = if near_marker { spec.marker_edge_samples } else { spec.edge_samples } as usize;
                let among = tiles.objects_at(i, j);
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
                sum / (n * n) as f64
            };
        }
    });
}

/// Vignetting, defocus, exposure, shot and read noise: the pixels of a traced frame.
fn finish(radiance: &[f64], vignette: &[f64], w: usize, h: usize, spec: &RenderSpec, noise_key: u64) -> Frame {
    let mut image: Vec<f32> = radiance.iter().zip(vignette).map(|(value, v)| (value * v) as f32).collect();
    if !spec.ideal && spec.defocus_sigma_px > 0.0 {
        image = gaussian_blur(&image, w, h, spec.defocus_sigma_px);
    }
    let gain = FULL_SCALE_DN * spec.exposure;
    let mut pixels = vec![0u8; w * h];
    parallel_bands(&mut pixels, TILE_PX * w, |band, rows| {
        for (k, out) in rows.iter_mut().enumerate() {
            let k = band * TILE_PX * w + k;
            let signal = image[k] as f64 * gain;
            let noisy = if spec.ideal {
                signal
            } else {
                let sigma = (spec.read_noise_dn.powi(2) + spec.shot_noise_gain * signal.max(0.0)).sqrt();
                let k = k as u64;
                signal + sigma * gauss_from(hash(&[noise_key, k, 1]), hash(&[noise_key, k, 2]))
            };
            *out = noisy.round().clamp(0.0, 255.0) as u8;
        }
    });
    Frame { width: w, height: h, pixels }
}

/// Runs `f(band, slice)` for every band of `band_len` items of `data` on all cores, bands dealt
/// out in turn (which balances the cost: the robot is in a few bands only).
fn parallel_bands<T: Send>(data: &mut [T], band_len: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    parallel_band_pairs(data, &mut [] as &mut [()], band_len, |band, slice, _| f(band, slice));
}

/// `parallel_bands` over two slices at once, band by band (`b` may be shorter, or empty).
fn parallel_band_pairs<A: Send, B: Send>(a: &mut [A], b: &mut [B], band_len: usize, f: impl Fn(usize, &mut [A], &mut [B]) + Sync) {
    let band_len = band_len.max(1);
    let mut b_bands = b.chunks_mut(band_len);
    let bands: Vec<(usize, &mut [A], &mut [B])> =
        a.chunks_mut(band_len).enumerate().map(|(k, a)| (k, a, b_bands.next().unwrap_or(&mut []))).collect();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(bands.len().max(1));
    let mut per_thread: Vec<Vec<(usize, &mut [A], &mut [B])>> = (0..threads).map(|_| Vec::new()).collect();
    for (k, band) in bands.into_iter().enumerate() {
        per_thread[k % threads].push(band);
    }
    let f = &f;
    std::thread::scope(|scope| {
        for bands in per_thread {
            scope.spawn(move || {
                for (band, a, b) in bands {
                    f(band, a, b);
                }
            });
        }
    });
}

/// Separable Gaussian blur with edge clamping.
pub fn gaussian_blur(image: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    let radius = (3.0 * sigma).ceil() as isize;
    let mut kernel: Vec<f32> = (-radius..=radius).map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp() as f32).collect();
    let total: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= total);
    let kernel = &kernel;
    let horizontal: Vec<Vec<f32>> = parallel_rows(h, |j| {
        let row = &image[j * w..(j + 1) * w];
        (0..w as isize)
            .map(|i| {
                kernel
                    .iter()
                    .enumerate()
                    .map(|(k, wgt)| wgt * row[(i + k as isize - radius).clamp(0, w as isize - 1) as usize])
                    .sum()
            })
            .collect()
    });
    let horizontal = &horizontal;
    let vertical: Vec<Vec<f32>> = parallel_rows(h, |j| {
        (0..w)
            .map(|i| {
                kernel
                    .iter()
                    .enumerate()
                    .map(|(k, wgt)| wgt * horizontal[(j as isize + k as isize - radius).clamp(0, h as isize - 1) as usize][i])
                    .sum()
            })
            .collect()
    });
    vertical.into_iter().flatten().collect()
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
        let scene = Scene::new(vec![plate], vec![], Background::Wall { albedo: 1.0, distance_mm: 2000.0 });
        let spec = RenderSpec { ideal: true, edge_samples: 16, vignetting: 0.0, exposure: 1.0, ..RenderSpec::default() };
        let lighting = Lighting { lamp: Point3::origin(), ambient: 0.0, reference_mm: 2000.0 };
        let pose = Pose { rotation: nalgebra::Rotation3::identity(), translation: Vector3::zeros() };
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
        assert_eq!(parallel_rows(37, |r| r * 2), (0..37).map(|r| r * 2).collect::<Vec<_>>());
    }
}
