//! Image formation: a ray per pixel corner through the true camera model (with distortion); a
//! pixel whose four corners see one surface takes their mean, a pixel that straddles an edge
//! is supersampled on a regular grid (more densely on markers), so edges land to a small
//! fraction of a pixel. Then lamp falloff and vignetting, defocus blur, shot and read noise.
//! Deterministic for a seed and parallel over rows.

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
        Ok(Self { width, height, rays })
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
    let world_from_camera = camera_from_world.inverse();
    let origin = Point3::from(world_from_camera.translation);
    let rot = world_from_camera.rotation;
    let trace = |ray_cam: &Vector3<f64>| {
        let hit = scene.trace(&origin, &(rot * ray_cam));
        (hit.id, lighting.radiance(hit.albedo, &hit.point, &hit.normal))
    };
    // Every pixel corner once.
    let corners: Vec<Vec<(u64, f64)>> = parallel_rows(h + 1, |j| {
        (0..=w)
            .map(|i| {
                let [x, y] = grid.corner(i, j);
                trace(&Vector3::new(x, y, 1.0))
            })
            .collect()
    });
    // Per pixel: 0 flat, 1 straddles an edge, 2 straddles a marker's edge.
    let kinds: Vec<Vec<u8>> = parallel_rows(h, |j| {
        (0..w)
            .map(|i| {
                let c = [corners[j][i].0, corners[j][i + 1].0, corners[j + 1][i].0, corners[j + 1][i + 1].0];
                if c.iter().all(|k| *k == c[0]) {
                    0
                } else if c.iter().any(|k| class_of(*k) & MARKER_CLASS != 0) {
                    2
                } else {
                    1
                }
            })
            .collect()
    });
    let vignetting = spec.vignetting;
    let rows: Vec<Vec<f32>> = parallel_rows(h, |j| {
        let mut row = Vec::with_capacity(w);
        for i in 0..w {
            let c = [corners[j][i], corners[j][i + 1], corners[j + 1][i], corners[j + 1][i + 1]];
            // Next to a marker's edge a pixel is sampled too: a marker's corner can poke into
            // a pixel without covering any of its corners.
            let near_marker = (j.saturating_sub(1)..(j + 2).min(h))
                .any(|jj| (i.saturating_sub(1)..(i + 2).min(w)).any(|ii| kinds[jj][ii] == 2));
            let value = if kinds[j][i] == 0 && !near_marker {
                c.iter().map(|k| k.1).sum::<f64>() / 4.0
            } else {
                let n = if near_marker { spec.marker_edge_samples } else { spec.edge_samples } as usize;
                let mut sum = 0.0;
                for sj in 0..n {
                    for si in 0..n {
                        // An n-rooks grid: n² distinct offsets along each axis, so even an
                        // axis-aligned edge is resolved to 1/n² of a pixel.
                        let (fi, fj, nf) = (si as f64, sj as f64, n as f64);
                        let (u, v) = ((fi + (fj + 0.5) / nf) / nf, (fj + (fi + 0.5) / nf) / nf);
                        sum += trace(&grid.ray(i, j, u, v)).1;
                    }
                }
                sum / (n * n) as f64
            };
            let centre = grid.ray(i, j, 0.5, 0.5);
            let cos = 1.0 / centre.norm();
            row.push((value * cos.powf(4.0 * vignetting)) as f32);
        }
        row
    });
    let mut image: Vec<f32> = rows.into_iter().flatten().collect();
    if !spec.ideal && spec.defocus_sigma_px > 0.0 {
        image = gaussian_blur(&image, w, h, spec.defocus_sigma_px);
    }
    let gain = FULL_SCALE_DN * spec.exposure;
    let pixels: Vec<Vec<u8>> = parallel_rows(h, |j| {
        (0..w)
            .map(|i| {
                let signal = image[j * w + i] as f64 * gain;
                let noisy = if spec.ideal {
                    signal
                } else {
                    let sigma = (spec.read_noise_dn.powi(2) + spec.shot_noise_gain * signal.max(0.0)).sqrt();
                    let k = (j * w + i) as u64;
                    signal + sigma * gauss_from(hash(&[noise_key, k, 1]), hash(&[noise_key, k, 2]))
                };
                noisy.round().clamp(0.0, 255.0) as u8
            })
            .collect()
    });
    Frame { width: w, height: h, pixels: pixels.into_iter().flatten().collect() }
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
