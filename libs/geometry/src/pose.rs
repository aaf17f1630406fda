//! Extrinsics: `camera_from_world` (R, T) from 2D–3D correspondences. A closed-form start
//! that needs no prior (a homography for planar points, DLT otherwise), then Levenberg–Marquardt
//! on the reprojection error (the paper's equation 1).

use crate::camera::CameraModel;
use crate::lm::{self, Loss, Options, Problem, Report};
use crate::GeometryError;
use faer::Mat;
use nalgebra::{
    DMatrix, Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector2,
    Vector3,
};

/// A rigid transform taking world points into the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

/// Frames compose as their names say: `a_from_c = a_from_b * b_from_c`.
impl std::ops::Mul for Pose {
    type Output = Pose;
    fn mul(self, b_from_c: Pose) -> Pose {
        Pose {
            rotation: self.rotation * b_from_c.rotation,
            translation: self.rotation * b_from_c.translation + self.translation,
        }
    }
}

impl Pose {
    pub fn transform(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.rotation * p.coords + self.translation
    }

    /// OpenCV's Rodrigues vector.
    pub fn rvec(&self) -> Vector3<f64> {
        // Through the quaternion: Rotation3::scaled_axis's acos is NaN just past ±1.
        UnitQuaternion::from_rotation_matrix(&self.rotation).scaled_axis()
    }

    pub fn from_rvec_tvec(rvec: Vector3<f64>, tvec: Vector3<f64>) -> Self {
        Self {
            rotation: Rotation3::from_scaled_axis(rvec),
            translation: tvec,
        }
    }

    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(self.translation),
            UnitQuaternion::from_rotation_matrix(&self.rotation),
        )
    }

    pub fn inverse(&self) -> Pose {
        let r = self.rotation.inverse();
        Pose {
            rotation: r,
            translation: -(r * self.translation),
        }
    }

    /// Left-multiplied update: R ← exp(ω)·R, T ← T + v, with delta = (ω, v).
    pub fn retract(&self, delta: &[f64]) -> Pose {
        let w = Vector3::new(delta[0], delta[1], delta[2]);
        Pose {
            rotation: {
                let mut r = Rotation3::from_scaled_axis(w) * self.rotation;
                r.renormalize(); // keep R orthonormal over many updates
                r
            },
            translation: self.translation + Vector3::new(delta[3], delta[4], delta[5]),
        }
    }
}

/// The cross-product matrix [v]×.
pub(crate) fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The reprojection problem for one camera pose.
pub struct Reprojection<'a> {
    pub camera: &'a CameraModel,
    pub world: &'a [Point3<f64>],
    pub pixels: &'a [Point2<f64>],
}

impl Problem for Reprojection<'_> {
    type Params = Pose;

    fn dof(&self) -> usize {
        6
    }
    fn residual_count(&self) -> usize {
        2 * self.world.len()
    }
    fn block_size(&self) -> usize {
        2
    }

    fn evaluate(&self, pose: &Pose, r: &mut [f64], jacobian: Option<&mut Mat<f64>>) -> bool {
        let mut jac = jacobian;
        for (i, (x, u)) in self.world.iter().zip(self.pixels).enumerate() {
            let rx = pose.rotation * x.coords;
            let p = rx + pose.translation;
            let Ok((px, jp)) = self.camera.project_with_jacobian(&p) else {
                return false;
            };
            r[2 * i] = px.x - u.x;
            r[2 * i + 1] = px.y - u.y;
            if let Some(j) = jac.as_deref_mut() {
                let jw = jp * (-skew(&rx));
                for row in 0..2 {
                    for c in 0..3 {
                        j[(2 * i + row, c)] = jw[(row, c)];
                        j[(2 * i + row, 3 + c)] = jp[(row, c)];
                    }
                }
            }
        }
        true
    }

    fn retract(&self, pose: &Pose, delta: &[f64]) -> Pose {
        pose.retract(delta)
    }
}

/// Where a pixel's ray meets the world plane z = `plane_z_mm` (the sheet is z = 0, a marker
/// hangs below it at its negative depth), in world coordinates.
pub fn pixel_on_plane(
    camera: &CameraModel,
    camera_from_world: &Pose,
    px: &Point2<f64>,
    plane_z_mm: f64,
) -> Result<Point3<f64>, GeometryError> {
    let world_from_camera = camera_from_world.inverse();
    let origin = world_from_camera.translation;
    let ray = world_from_camera.rotation * camera.back_project(px)?;
    if ray.z.abs() < 1e-12 {
        return Err(GeometryError::Numerical(
            "a pixel's ray is parallel to the plane".into(),
        ));
    }
    let s = (plane_z_mm - origin.z) / ray.z;
    if s <= 0.0 {
        return Err(GeometryError::BehindCamera);
    }
    Ok(Point3::from(origin + ray * s))
}

/// A solved pose with its fit report.
#[derive(Debug, Clone)]
pub struct PoseSolution {
    pub camera_from_world: Pose,
    pub report: Report,
}

impl PoseSolution {
    /// 6x6 covariance of (ω, v) for pixel noise of standard deviation `sigma_px`.
    pub fn covariance(&self, sigma_px: f64) -> Option<nalgebra::Matrix6<f64>> {
        let c = self.report.covariance.as_ref()?;
        Some(nalgebra::Matrix6::from_fn(|r, k| {
            c[(r, k)] * sigma_px * sigma_px
        }))
    }
}

/// Options for `solve_pnp`; the defaults converge to machine precision.
#[derive(Debug, Clone, Copy)]
pub struct PnpOptions {
    pub lm: Options,
}

impl Default for PnpOptions {
    fn default() -> Self {
        Self {
            lm: Options {
                loss: Loss::Squared,
                ..Options::default()
            },
        }
    }
}

/// `camera_from_world` from at least 4 (planar) or 6 (general) correspondences.
pub fn solve_pnp(
    camera: &CameraModel,
    world: &[Point3<f64>],
    pixels: &[Point2<f64>],
    options: &PnpOptions,
) -> Result<PoseSolution, GeometryError> {
    let start = initial_pose(camera, world, pixels)?;
    refine_pose(camera, world, pixels, start, options)
}

/// LM refinement of a pose from a given start (the previous extrinsics, say).
pub fn refine_pose(
    camera: &CameraModel,
    world: &[Point3<f64>],
    pixels: &[Point2<f64>],
    start: Pose,
    options: &PnpOptions,
) -> Result<PoseSolution, GeometryError> {
    if world.len() != pixels.len() {
        return Err(GeometryError::Invalid(format!(
            "{} world points but {} pixels",
            world.len(),
            pixels.len()
        )));
    }
    let problem = Reprojection {
        camera,
        world,
        pixels,
    };
    let (pose, report) = lm::solve(&problem, start, &options.lm)?;
    Ok(PoseSolution {
        camera_from_world: pose,
        report,
    })
}

/// The two poses of a planar target, both refined: a plane seen nearly face-on (or small in
/// the image) fits its corners almost equally well tilted either way about the line of sight,
/// the planar ambiguity every fiducial package reports. `plane` is the target in its own
/// frame (z = 0). Best fit first; the second is `None` where it does not converge or lies
/// behind the camera.
pub fn solve_planar_pnp_both(
    camera: &CameraModel,
    plane: &[Point2<f64>],
    pixels: &[Point2<f64>],
    options: &PnpOptions,
) -> Result<(PoseSolution, Option<PoseSolution>), GeometryError> {
    if plane.len() != pixels.len() || plane.len() < 4 {
        return Err(GeometryError::Invalid(format!(
            "{} plane points and {} pixels: a planar pose needs 4 of each",
            plane.len(),
            pixels.len()
        )));
    }
    let normalized = pixels
        .iter()
        .map(|p| camera.normalize(p).map(Point2::from))
        .collect::<Result<Vec<_>, _>>()?;
    let world: Vec<Point3<f64>> = plane.iter().map(|p| Point3::new(p.x, p.y, 0.0)).collect();
    let [first, second] = ippe(plane, &normalized)?;
    let a = refine_pose(camera, &world, pixels, first, options)?;
    let b = refine_pose(camera, &world, pixels, second, options).ok();
    let cost = |s: &PoseSolution| s.report.final_cost;
    Ok(match b {
        Some(b) if cost(&b) < cost(&a) => (b, Some(a)),
        b => (a, b),
    })
}

/// IPPE (Collins and Bartoli, "Infinitesimal Plane-Based Pose Estimation", IJCV 2014): the two
/// rotations that explain the homography's first-order behaviour at the target's centroid,
/// each with its least-squares translation. `image` is in normalised coordinates.
pub fn ippe(plane: &[Point2<f64>], image: &[Point2<f64>]) -> Result<[Pose; 2], GeometryError> {
    let n = plane.len() as f64;
    let centroid = plane.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
    let centred: Vec<Point2<f64>> = plane.iter().map(|p| p - centroid).collect();
    let h = homography(&centred, image)?;
    if h[(2, 2)].abs() < 1e-12 {
        return Err(GeometryError::Numerical(
            "the target's centre maps to infinity".into(),
        ));
    }
    let h = h / h[(2, 2)];
    // Where the centre goes (v) and the homography's Jacobian there (J = dv/dx).
    let v = Vector2::new(h[(0, 2)], h[(1, 2)]);
    let j = nalgebra::Matrix2::new(
        h[(0, 0)] - v.x * h[(2, 0)],
        h[(0, 1)] - v.x * h[(2, 1)],
        h[(1, 0)] - v.y * h[(2, 0)],
        h[(1, 1)] - v.y * h[(2, 1)],
    );
    // With Rv turning the centre's ray onto the optical axis, J = B·M₂/t_z, where M = Rv·R
    // and B = [I | −v]·Rv⁻¹ on its first two columns (the third maps to zero).
    let ray = Vector3::new(v.x, v.y, 1.0).normalize();
    let rv = Rotation3::rotation_between(&ray, &Vector3::z()).unwrap_or_else(Rotation3::identity);
    let rv_t = rv.inverse();
    let m_inv = rv_t.matrix();
    let b = nalgebra::Matrix2::new(
        m_inv[(0, 0)] - v.x * m_inv[(2, 0)],
        m_inv[(0, 1)] - v.x * m_inv[(2, 1)],
        m_inv[(1, 0)] - v.y * m_inv[(2, 0)],
        m_inv[(1, 1)] - v.y * m_inv[(2, 1)],
    );
    let a = b
        .try_inverse()
        .ok_or_else(|| GeometryError::Numerical("degenerate view of the target".into()))?
        * j;
    // A rotation's 2x2 block has largest singular value 1: the scale is 1/t_z.
    let gamma = a.singular_values().max();
    if !(gamma > 0.0 && gamma.is_finite()) {
        return Err(GeometryError::Numerical("degenerate homography".into()));
    }
    let r2 = a / gamma;
    let b0 = (1.0 - r2[(0, 0)].powi(2) - r2[(1, 0)].powi(2))
        .max(0.0)
        .sqrt();
    let mut b1 = (1.0 - r2[(0, 1)].powi(2) - r2[(1, 1)].powi(2))
        .max(0.0)
        .sqrt();
    // The two columns are orthogonal: b0·b1 = −(r00·r01 + r10·r11).
    if r2[(0, 0)] * r2[(0, 1)] + r2[(1, 0)] * r2[(1, 1)] > 0.0 {
        b1 = -b1;
    }
    let pose = |sign: f64| -> Result<Pose, GeometryError> {
        let c0 = Vector3::new(r2[(0, 0)], r2[(1, 0)], sign * b0);
        let c1 = Vector3::new(r2[(0, 1)], r2[(1, 1)], sign * b1);
        let m = Matrix3::from_columns(&[c0, c1, c0.cross(&c1)]);
        let rotation = rv_t * nearest_rotation(&m);
        let translation = planar_translation(&rotation, &centred, image)?;
        // Back to the target's own origin: x = x' + centroid.
        let translation = translation - rotation * Vector3::new(centroid.x, centroid.y, 0.0);
        Ok(Pose {
            rotation,
            translation,
        })
    };
    Ok([pose(-1.0)?, pose(1.0)?])
}

/// The translation that best fits `image` (normalised) for a given rotation of a planar target:
/// x·(r₃·X + t_z) = r₁·X + t_x and the same in y, linear in t.
fn planar_translation(
    rotation: &Rotation3<f64>,
    plane: &[Point2<f64>],
    image: &[Point2<f64>],
) -> Result<Vector3<f64>, GeometryError> {
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (p, q) in plane.iter().zip(image) {
        let x = rotation * Vector3::new(p.x, p.y, 0.0);
        for (row, rhs) in [
            (Vector3::new(1.0, 0.0, -q.x), q.x * x.z - x.x),
            (Vector3::new(0.0, 1.0, -q.y), q.y * x.z - x.y),
        ] {
            ata += row * row.transpose();
            atb += row * rhs;
        }
    }
    ata.try_inverse()
        .map(|inv| inv * atb)
        .ok_or_else(|| GeometryError::Numerical("the target's translation is undetermined".into()))
}

/// A closed-form pose that needs no prior.
pub fn initial_pose(
    camera: &CameraModel,
    world: &[Point3<f64>],
    pixels: &[Point2<f64>],
) -> Result<Pose, GeometryError> {
    if world.len() != pixels.len() {
        return Err(GeometryError::Invalid(format!(
            "{} world points but {} pixels",
            world.len(),
            pixels.len()
        )));
    }
    if world.len() < 4 {
        return Err(GeometryError::Invalid(format!(
            "{} points: a pose needs at least 4",
            world.len()
        )));
    }
    let normalized = pixels
        .iter()
        .map(|p| camera.normalize(p))
        .collect::<Result<Vec<_>, _>>()?;
    let normalized: Vec<Point2<f64>> = normalized.into_iter().map(Point2::from).collect();
    let centroid = world.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / world.len() as f64;
    let centred = DMatrix::from_fn(world.len(), 3, |r, c| world[r][c] - centroid[c]);
    let svd = centred.clone().svd(false, true);
    let v_t = svd
        .v_t
        .ok_or_else(|| GeometryError::Numerical("SVD failed".into()))?;
    let s = &svd.singular_values;
    let (largest, smallest) = (s.max(), s.min());
    if largest <= 0.0 {
        return Err(GeometryError::Invalid("all world points coincide".into()));
    }
    if smallest <= 1e-9 * largest {
        // Planar: plane axes are the two leading right singular vectors.
        let order = sorted_desc(s.as_slice());
        let e1 = Vector3::from_iterator(v_t.row(order[0]).iter().copied());
        let e2 = Vector3::from_iterator(v_t.row(order[1]).iter().copied());
        let e3 = e1.cross(&e2);
        let plane_from_world_r =
            Matrix3::from_rows(&[e1.transpose(), e2.transpose(), e3.transpose()]);
        let plane: Vec<Point2<f64>> = world
            .iter()
            .map(|p| {
                let q = plane_from_world_r * (p.coords - centroid);
                Point2::new(q.x, q.y)
            })
            .collect();
        let camera_from_plane = planar_pose(&plane, &normalized)?;
        // camera_from_world = camera_from_plane ∘ plane_from_world
        let r = camera_from_plane.rotation * Rotation3::from_matrix_unchecked(plane_from_world_r);
        let t = camera_from_plane.translation - r * centroid;
        Ok(Pose {
            rotation: r,
            translation: t,
        })
    } else {
        dlt_pose(world, &normalized)
    }
}

fn sorted_desc(v: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[b].partial_cmp(&v[a]).unwrap());
    idx
}

/// Similarity that centres points and scales their mean distance to √2 (Hartley).
fn normalizer(points: &[Point2<f64>]) -> Matrix3<f64> {
    let n = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p.x / n, y + p.y / n));
    let mean_dist = points
        .iter()
        .map(|p| ((p.x - mx).powi(2) + (p.y - my).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    let s = if mean_dist > 0.0 {
        std::f64::consts::SQRT_2 / mean_dist
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * mx, 0.0, s, -s * my, 0.0, 0.0, 1.0)
}

/// Homography taking plane points to normalised image points (DLT, Hartley-normalised).
pub fn homography(
    plane: &[Point2<f64>],
    image: &[Point2<f64>],
) -> Result<Matrix3<f64>, GeometryError> {
    let (ta, tb) = (normalizer(plane), normalizer(image));
    let mut a = DMatrix::<f64>::zeros(2 * plane.len().max(5), 9);
    for (i, (p, q)) in plane.iter().zip(image).enumerate() {
        let p = ta * Vector3::new(p.x, p.y, 1.0);
        let q = tb * Vector3::new(q.x, q.y, 1.0);
        let (x, y, u, v) = (p.x, p.y, q.x, q.y);
        let rows = [
            [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u],
            [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v],
        ];
        for (k, row) in rows.iter().enumerate() {
            for (c, value) in row.iter().enumerate() {
                a[(2 * i + k, c)] = *value;
            }
        }
    }
    let h = null_vector(a)?;
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let tb_inv = tb
        .try_inverse()
        .ok_or_else(|| GeometryError::Numerical("degenerate image points".into()))?;
    Ok(tb_inv * hn * ta)
}

fn null_vector(a: DMatrix<f64>) -> Result<Vec<f64>, GeometryError> {
    let svd = a.svd(false, true);
    let v_t = svd
        .v_t
        .ok_or_else(|| GeometryError::Numerical("SVD failed".into()))?;
    let order = sorted_desc(svd.singular_values.as_slice());
    let last = *order.last().unwrap();
    Ok(v_t.row(last).iter().copied().collect())
}

/// Nearest rotation to a 3x3 matrix (SVD), with det +1.
fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Rotation3::from_matrix_unchecked(u * d * v_t)
}

fn planar_pose(plane: &[Point2<f64>], image: &[Point2<f64>]) -> Result<Pose, GeometryError> {
    let h = homography(plane, image)?;
    let (h1, h2, h3) = (
        h.column(0).into_owned(),
        h.column(1).into_owned(),
        h.column(2).into_owned(),
    );
    let mut scale = 2.0 / (h1.norm() + h2.norm());
    // The plane must lie in front of the camera.
    if h3.z * scale < 0.0 {
        scale = -scale;
    }
    let r1 = h1 * scale;
    let r2 = h2 * scale;
    let r = nearest_rotation(&Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]));
    Ok(Pose {
        rotation: r,
        translation: h3 * scale,
    })
}

fn dlt_pose(world: &[Point3<f64>], image: &[Point2<f64>]) -> Result<Pose, GeometryError> {
    if world.len() < 6 {
        return Err(GeometryError::Invalid(format!(
            "{} non-coplanar points: the closed-form start needs 6",
            world.len()
        )));
    }
    let mut a = DMatrix::<f64>::zeros(2 * world.len(), 12);
    for (i, (p, q)) in world.iter().zip(image).enumerate() {
        let x = [p.x, p.y, p.z, 1.0];
        for c in 0..4 {
            a[(2 * i, c)] = x[c];
            a[(2 * i, 8 + c)] = -q.x * x[c];
            a[(2 * i + 1, 4 + c)] = x[c];
            a[(2 * i + 1, 8 + c)] = -q.y * x[c];
        }
    }
    let p = null_vector(a)?;
    let m = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
    let mut t = Vector3::new(p[3], p[7], p[11]);
    let mut scale = 3.0 / m.svd(false, false).singular_values.sum();
    let centroid = world.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / world.len() as f64;
    if ((m * centroid + t) * scale).z < 0.0 {
        scale = -scale;
    }
    let r = nearest_rotation(&(m * scale));
    t *= scale;
    Ok(Pose {
        rotation: r,
        translation: t,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::camera::Distortion;

    pub fn test_camera() -> CameraModel {
        CameraModel::new(
            1200.0,
            1195.0,
            960.0,
            540.0,
            Distortion::Polynomial(crate::Polynomial {
                k1: -0.12,
                k2: 0.05,
                p1: 0.001,
                p2: -0.0005,
                k3: -0.01,
                ..Default::default()
            }),
            1920,
            1080,
        )
    }

    pub fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn gauss(seed: &mut u64) -> f64 {
        let (u1, u2) = (lcg(seed).max(1e-300), lcg(seed));
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// A camera 2–3 m below a plane of points, looking up at it from a random direction.
    pub fn random_pose(seed: &mut u64) -> Pose {
        let axis = Vector3::new(lcg(seed) - 0.5, lcg(seed) - 0.5, lcg(seed) - 0.5) * 0.6;
        let rotation = Rotation3::from_scaled_axis(axis)
            * Rotation3::from_scaled_axis(Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        let centre = Vector3::new(
            1400.0 + 300.0 * (lcg(seed) - 0.5),
            800.0 + 300.0 * (lcg(seed) - 0.5),
            0.0,
        );
        let distance = 2000.0 + 1000.0 * lcg(seed);
        // Camera on the optical axis through `centre`, `distance` away.
        let translation = Vector3::new(0.0, 0.0, distance) - rotation * centre;
        Pose {
            rotation,
            translation,
        }
    }

    fn planar_points(seed: &mut u64, n: usize) -> Vec<Point3<f64>> {
        (0..n)
            .map(|_| Point3::new(1000.0 + 800.0 * lcg(seed), 500.0 + 600.0 * lcg(seed), 0.0))
            .collect()
    }

    /// A 45 mm square seen at `tilt_rad` from face-on, 2 m from the camera, off the axis.
    fn square_view(tilt_rad: f64, about: Vector3<f64>) -> (Vec<Point2<f64>>, Pose) {
        let h = 22.5;
        let plane = vec![
            Point2::new(-h, h),
            Point2::new(h, h),
            Point2::new(h, -h),
            Point2::new(-h, -h),
        ];
        let truth = Pose {
            rotation: Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(about), tilt_rad),
            translation: Vector3::new(150.0, -80.0, 2000.0),
        };
        (plane, truth)
    }

    #[test]
    fn ippe_gives_the_true_pose_and_its_mirror_for_a_face_on_square() {
        let camera = test_camera();
        for (tilt, about) in [
            (0.02, Vector3::new(1.0, 0.3, 0.0)),
            (0.15, Vector3::new(-0.2, 1.0, 0.0)),
            (0.6, Vector3::new(1.0, 1.0, 0.0)),
        ] {
            let (plane, truth) = square_view(tilt, about);
            let pixels: Vec<Point2<f64>> = plane
                .iter()
                .map(|p| {
                    camera
                        .project(&truth.transform(&Point3::new(p.x, p.y, 0.0)))
                        .unwrap()
                })
                .collect();
            let (best, other) =
                solve_planar_pnp_both(&camera, &plane, &pixels, &PnpOptions::default()).unwrap();
            let angle = |a: &Pose, b: &Pose| {
                UnitQuaternion::from_rotation_matrix(&(a.rotation * b.rotation.inverse())).angle()
            };
            assert!(
                angle(&best.camera_from_world, &truth) < 1e-7,
                "tilt {tilt}: {:?}",
                best.camera_from_world
            );
            assert!((best.camera_from_world.translation - truth.translation).norm() < 1e-4);
            let other = other.expect("the mirrored pose");
            let normal = |p: &Pose| p.rotation * Vector3::z();
            // The other minimum tilts the other way about the line of sight.
            let tilt_other = normal(&other.camera_from_world).angle(&normal(&truth));
            assert!(
                tilt_other > tilt,
                "tilt {tilt}: the other solution is {tilt_other} rad from the truth"
            );
            eprintln!(
                "tilt {tilt}: the other pose is {tilt_other:.3} rad away, fitting to {:.2e} px",
                other.report.rms_block_norm
            );
        }
    }

    #[test]
    fn with_corner_noise_a_face_on_square_fits_both_ways() {
        // The ambiguity: at 1 degree from face-on, 0.2 px of corner noise, both poses explain
        // the corners within the noise.
        let camera = test_camera();
        let (plane, truth) = square_view(0.02, Vector3::new(1.0, 0.0, 0.0));
        let mut seed = 5;
        let pixels: Vec<Point2<f64>> = plane
            .iter()
            .map(|p| {
                camera
                    .project(&truth.transform(&Point3::new(p.x, p.y, 0.0)))
                    .unwrap()
                    + Vector2::new(gauss(&mut seed), gauss(&mut seed)) * 0.2
            })
            .collect();
        let (best, other) =
            solve_planar_pnp_both(&camera, &plane, &pixels, &PnpOptions::default()).unwrap();
        let other = other.unwrap();
        assert!(
            best.report.rms_block_norm < 0.5 && other.report.rms_block_norm < 0.5,
            "{} {}",
            best.report.rms_block_norm,
            other.report.rms_block_norm
        );
    }

    #[test]
    fn recovers_random_poses_exactly_from_noiseless_points() {
        let camera = test_camera();
        let mut seed = 11;
        for trial in 0..200 {
            let truth = random_pose(&mut seed);
            let planar = trial % 2 == 0;
            let world: Vec<Point3<f64>> = if planar {
                planar_points(&mut seed, 16)
            } else {
                (0..16)
                    .map(|_| {
                        Point3::new(
                            1000.0 + 800.0 * lcg(&mut seed),
                            500.0 + 600.0 * lcg(&mut seed),
                            -200.0 * lcg(&mut seed),
                        )
                    })
                    .collect()
            };
            let pixels: Vec<Point2<f64>> = world
                .iter()
                .map(|p| camera.project(&truth.transform(p)).unwrap())
                .collect();
            let got = solve_pnp(&camera, &world, &pixels, &PnpOptions::default()).unwrap();
            let dr = UnitQuaternion::from_rotation_matrix(
                &(got.camera_from_world.rotation * truth.rotation.inverse()),
            )
            .angle();
            let dt = (got.camera_from_world.translation - truth.translation).norm();
            assert!(
                dr < 1e-9 && dt < 1e-6,
                "trial {trial} planar {planar}: {dr} rad, {dt} mm, {:?}",
                got.report
            );
            assert!(got.report.rms_block_norm < 1e-8);
        }
    }

    #[test]
    fn noisy_poses_fall_within_the_propagated_covariance() {
        let camera = test_camera();
        let sigma = 0.3;
        let mut seed = 5;
        let truth = random_pose(&mut seed);
        let world = planar_points(&mut seed, 16);
        let clean: Vec<Point2<f64>> = world
            .iter()
            .map(|p| camera.project(&truth.transform(p)).unwrap())
            .collect();
        // Mahalanobis distances of the errors, (ω, v) in the solver's update coordinates,
        // follow a chi-square law with 6 degrees of freedom (mean 6).
        let trials = 300;
        let mut total = 0.0;
        for _ in 0..trials {
            let noisy: Vec<Point2<f64>> = clean
                .iter()
                .map(|p| {
                    Point2::new(
                        p.x + sigma * gauss(&mut seed),
                        p.y + sigma * gauss(&mut seed),
                    )
                })
                .collect();
            let got = solve_pnp(&camera, &world, &noisy, &PnpOptions::default()).unwrap();
            let cov = got.covariance(sigma).unwrap();
            let w = UnitQuaternion::from_rotation_matrix(
                &(truth.rotation * got.camera_from_world.rotation.inverse()),
            )
            .scaled_axis();
            // Error of the truth relative to the estimate, in update coordinates.
            let err = nalgebra::Vector6::new(
                w.x,
                w.y,
                w.z,
                truth.translation.x - got.camera_from_world.translation.x,
                truth.translation.y - got.camera_from_world.translation.y,
                truth.translation.z - got.camera_from_world.translation.z,
            );
            let m = err.transpose() * cov.try_inverse().unwrap() * err;
            total += m[(0, 0)];
        }
        let mean = total / trials as f64;
        assert!(
            (4.8..7.2).contains(&mean),
            "mean Mahalanobis² {mean} should be near 6"
        );
    }

    #[test]
    fn homography_is_exact_on_four_points() {
        let plane = [
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 0.0),
            Point2::new(1.0, 1.0),
            Point2::new(0.0, 1.0),
        ];
        let h_true = Matrix3::new(1.2, 0.1, 3.0, -0.2, 0.9, 1.0, 0.01, 0.02, 1.0);
        let image: Vec<Point2<f64>> = plane
            .iter()
            .map(|p| {
                let q = h_true * Vector3::new(p.x, p.y, 1.0);
                Point2::new(q.x / q.z, q.y / q.z)
            })
            .collect();
        let h = homography(&plane, &image).unwrap();
        let h = h / h[(2, 2)];
        assert!((h - h_true).norm() < 1e-10, "{h}");
    }
}
