//! OpenCV's camera models (the pinhole with its polynomial distortion, and the fisheye), with
//! analytic projection Jacobians, pixel back-projection, and the camera files OpenCV's
//! calibration sample and ROS write.

use crate::GeometryError;
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Point2, Rotation3, Vector2, Vector3};

/// OpenCV's pinhole distortion (`calibrateCamera`): radial k1 k2 k3 over the rational model's
/// denominator k4 k5 k6, tangential p1 p2, and the thin-prism terms s1..s4. The usual
/// five-coefficient ("plumb bob") model has k4..k6 and s1..s4 at zero.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Polynomial {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
    pub k4: f64,
    pub k5: f64,
    pub k6: f64,
    pub s1: f64,
    pub s2: f64,
    pub s3: f64,
    pub s4: f64,
}

/// OpenCV's fisheye model (`cv::fisheye`, Kannala–Brandt): a ray at θ from the axis is imaged at
/// θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸) of the focal length from the principal point.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Fisheye {
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
    pub k4: f64,
}

/// The lens models calibration chooses among, simplest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LensModel {
    /// k1 k2 p1 p2 k3 (OpenCV's default; ROS `plumb_bob`).
    Standard,
    /// The standard model over k4 k5 k6 (`CALIB_RATIONAL_MODEL`; ROS `rational_polynomial`).
    Rational,
    /// The rational model with s1..s4 (`CALIB_THIN_PRISM_MODEL`).
    ThinPrism,
    /// `cv::fisheye` k1..k4 (ROS `equidistant`).
    Fisheye,
}

impl LensModel {
    pub const ALL: [LensModel; 4] = [
        LensModel::Standard,
        LensModel::Rational,
        LensModel::ThinPrism,
        LensModel::Fisheye,
    ];

    /// The name in sgloc's files and options.
    pub fn name(self) -> &'static str {
        match self {
            LensModel::Standard => "standard",
            LensModel::Rational => "rational",
            LensModel::ThinPrism => "thin_prism",
            LensModel::Fisheye => "fisheye",
        }
    }

    /// The `distortion_model` a camera file carries (ROS's names where ROS has one).
    pub fn file_name(self) -> &'static str {
        match self {
            LensModel::Standard => "plumb_bob",
            LensModel::Rational => "rational_polynomial",
            LensModel::ThinPrism => "thin_prism",
            LensModel::Fisheye => "equidistant",
        }
    }

    /// From either name (`fisheye` and `equidistant` alike).
    pub fn parse(text: &str) -> Result<Self, GeometryError> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == text || m.file_name() == text)
            .ok_or_else(|| {
                GeometryError::Invalid(format!(
                    "lens model `{text}`: one of standard (plumb_bob), rational (rational_polynomial), thin_prism, fisheye (equidistant)"
                ))
            })
    }

    /// How many coefficients OpenCV gives the model.
    pub fn coefficients(self) -> usize {
        match self {
            LensModel::Standard => 5,
            LensModel::Rational => 8,
            LensModel::ThinPrism => 12,
            LensModel::Fisheye => 4,
        }
    }
}

/// A lens's distortion: where a ray's undistorted normalised coordinates (x/z, y/z) land.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    Polynomial(Polynomial),
    Fisheye(Fisheye),
}

impl Default for Distortion {
    fn default() -> Self {
        Distortion::Polynomial(Polynomial::default())
    }
}

impl Polynomial {
    pub fn model(&self) -> LensModel {
        if [self.s1, self.s2, self.s3, self.s4]
            .iter()
            .any(|&s| s != 0.0)
        {
            LensModel::ThinPrism
        } else if [self.k4, self.k5, self.k6].iter().any(|&k| k != 0.0) {
            LensModel::Rational
        } else {
            LensModel::Standard
        }
    }

    fn apply(&self, x: f64, y: f64) -> (Vector2<f64>, Matrix2<f64>) {
        let r2 = x * x + y * y;
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        let num = 1.0 + self.k1 * r2 + self.k2 * r4 + self.k3 * r6;
        let den = 1.0 + self.k4 * r2 + self.k5 * r4 + self.k6 * r6;
        let radial = num / den;
        let dnum = self.k1 + 2.0 * self.k2 * r2 + 3.0 * self.k3 * r4;
        let dden = self.k4 + 2.0 * self.k5 * r2 + 3.0 * self.k6 * r4;
        let dradial_dr2 = (dnum * den - num * dden) / (den * den);
        let (p1, p2) = (self.p1, self.p2);
        let xd =
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + self.s1 * r2 + self.s2 * r4;
        let yd =
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + self.s3 * r2 + self.s4 * r4;
        let dr_dx = dradial_dr2 * 2.0 * x;
        let dr_dy = dradial_dr2 * 2.0 * y;
        // d(s r² + s' r⁴)/dx = (s + 2 s' r²) 2x.
        let prism_x = self.s1 + 2.0 * self.s2 * r2;
        let prism_y = self.s3 + 2.0 * self.s4 * r2;
        let j = Matrix2::new(
            radial + x * dr_dx + 2.0 * p1 * y + 6.0 * p2 * x + prism_x * 2.0 * x,
            x * dr_dy + 2.0 * p1 * x + 2.0 * p2 * y + prism_x * 2.0 * y,
            y * dr_dx + 2.0 * p1 * x + 2.0 * p2 * y + prism_y * 2.0 * x,
            radial + y * dr_dy + 6.0 * p1 * y + 2.0 * p2 * x + prism_y * 2.0 * y,
        );
        (Vector2::new(xd, yd), j)
    }

    /// Inverts `apply` by Newton's method (OpenCV's fixed-point loop converges slower and
    /// stops at a looser tolerance). Fails where the model folds over.
    fn remove(&self, xd: f64, yd: f64) -> Result<Vector2<f64>, GeometryError> {
        let target = Vector2::new(xd, yd);
        let mut p = target;
        for _ in 0..50 {
            let (d, j) = self.apply(p.x, p.y);
            let residual = d - target;
            if residual.norm() < 1e-15 {
                return Ok(p);
            }
            let step = j.try_inverse().ok_or_else(|| {
                GeometryError::Numerical(format!("distortion is singular at ({xd}, {yd})"))
            })? * residual;
            p -= step;
            if step.norm() < 1e-16 {
                return Ok(p);
            }
        }
        let (d, _) = self.apply(p.x, p.y);
        if (d - target).norm() < 1e-10 {
            Ok(p)
        } else {
            Err(GeometryError::Numerical(format!(
                "undistortion of ({xd}, {yd}) did not converge (outside the model's valid field?)"
            )))
        }
    }
}

impl Fisheye {
    fn theta_d(&self, theta: f64) -> (f64, f64) {
        let t2 = theta * theta;
        let poly = 1.0 + t2 * (self.k1 + t2 * (self.k2 + t2 * (self.k3 + t2 * self.k4)));
        let dpoly = 1.0
            + t2 * (3.0 * self.k1
                + t2 * (5.0 * self.k2 + t2 * (7.0 * self.k3 + t2 * 9.0 * self.k4)));
        (theta * poly, dpoly)
    }

    fn apply(&self, x: f64, y: f64) -> (Vector2<f64>, Matrix2<f64>) {
        let r2 = x * x + y * y;
        let r = r2.sqrt();
        let (scale, dscale_dr_over_r) = if r < 1e-8 {
            // θd/r = 1 + (k1 − 1/3) r² + O(r⁴) by the series of atan.
            (1.0, 2.0 * (self.k1 - 1.0 / 3.0))
        } else {
            let theta = r.atan();
            let (theta_d, dtheta_d) = self.theta_d(theta);
            let dscale_dr = (dtheta_d / (1.0 + r2) * r - theta_d) / r2;
            (theta_d / r, dscale_dr / r)
        };
        let j = Matrix2::new(
            scale + dscale_dr_over_r * x * x,
            dscale_dr_over_r * x * y,
            dscale_dr_over_r * x * y,
            scale + dscale_dr_over_r * y * y,
        );
        (Vector2::new(x * scale, y * scale), j)
    }

    /// θ from θd by Newton's method, then r = tan θ: fails past 90° or where θd turns back.
    fn remove(&self, xd: f64, yd: f64) -> Result<Vector2<f64>, GeometryError> {
        let rd = xd.hypot(yd);
        if rd < 1e-15 {
            return Ok(Vector2::new(xd, yd));
        }
        let mut theta = rd.min(1.5);
        for _ in 0..50 {
            let (theta_d, dtheta_d) = self.theta_d(theta);
            if dtheta_d <= 0.0 {
                break;
            }
            let step = (theta_d - rd) / dtheta_d;
            theta -= step;
            if step.abs() < 1e-15 {
                break;
            }
        }
        let (theta_d, dtheta_d) = self.theta_d(theta);
        if !(0.0..std::f64::consts::FRAC_PI_2).contains(&theta)
            || dtheta_d <= 0.0
            || (theta_d - rd).abs() > 1e-10
        {
            return Err(GeometryError::Numerical(format!(
                "undistortion of ({xd}, {yd}) did not converge (outside the fisheye's valid field?)"
            )));
        }
        let scale = theta.tan() / rd;
        Ok(Vector2::new(xd * scale, yd * scale))
    }
}

impl Distortion {
    /// OpenCV's pinhole coefficient vector (4, 5, 8 or 12 values: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4]]]).
    pub fn from_slice(c: &[f64]) -> Result<Self, GeometryError> {
        let get = |i: usize| c.get(i).copied().unwrap_or(0.0);
        match c.len() {
            0 | 4 | 5 | 8 | 12 => Ok(Distortion::Polynomial(Polynomial {
                k1: get(0),
                k2: get(1),
                p1: get(2),
                p2: get(3),
                k3: get(4),
                k4: get(5),
                k5: get(6),
                k6: get(7),
                s1: get(8),
                s2: get(9),
                s3: get(10),
                s4: get(11),
            })),
            n => Err(GeometryError::Invalid(format!(
                "{n} distortion coefficients: OpenCV's pinhole model takes 4, 5, 8 or 12 (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4]]])"
            ))),
        }
    }

    /// The coefficients under `model` (OpenCV's order for that model).
    pub fn for_model(model: LensModel, c: &[f64]) -> Result<Self, GeometryError> {
        match model {
            LensModel::Fisheye => match *c {
                [k1, k2, k3, k4] => Ok(Distortion::Fisheye(Fisheye { k1, k2, k3, k4 })),
                _ => Err(GeometryError::Invalid(format!(
                    "{} distortion coefficients: the fisheye model takes 4 (k1 k2 k3 k4)",
                    c.len()
                ))),
            },
            LensModel::Standard | LensModel::Rational | LensModel::ThinPrism => {
                let d = Self::from_slice(c)?;
                if c.len() > model.coefficients() {
                    return Err(GeometryError::Invalid(format!(
                        "{} distortion coefficients: the {} model takes at most {}",
                        c.len(),
                        model.name(),
                        model.coefficients()
                    )));
                }
                Ok(d)
            }
        }
    }

    pub fn model(&self) -> LensModel {
        match self {
            Distortion::Polynomial(p) => p.model(),
            Distortion::Fisheye(_) => LensModel::Fisheye,
        }
    }

    /// OpenCV's coefficient vector for the model: 5, 8 or 12 values, or the fisheye's 4.
    pub fn to_vec(&self) -> Vec<f64> {
        match self {
            Distortion::Polynomial(d) => {
                let all = [
                    d.k1, d.k2, d.p1, d.p2, d.k3, d.k4, d.k5, d.k6, d.s1, d.s2, d.s3, d.s4,
                ];
                all[..d.model().coefficients()].to_vec()
            }
            Distortion::Fisheye(f) => vec![f.k1, f.k2, f.k3, f.k4],
        }
    }

    /// Distorts normalised image coordinates; returns the distorted point and d(out)/d(in).
    pub fn apply(&self, x: f64, y: f64) -> (Vector2<f64>, Matrix2<f64>) {
        match self {
            Distortion::Polynomial(d) => d.apply(x, y),
            Distortion::Fisheye(f) => f.apply(x, y),
        }
    }

    /// Inverts `apply`; fails where the model folds over or past its field.
    pub fn remove(&self, xd: f64, yd: f64) -> Result<Vector2<f64>, GeometryError> {
        match self {
            Distortion::Polynomial(d) => d.remove(xd, yd),
            Distortion::Fisheye(f) => f.remove(xd, yd),
        }
    }

    /// The distorted radius of a ray at undistorted radius `r` (tangential and prism terms
    /// aside): a lens maps so only while this grows with `r`.
    pub fn radial(&self, r: f64) -> f64 {
        match self {
            Distortion::Polynomial(d) => {
                let r2 = r * r;
                r * (1.0 + d.k1 * r2 + d.k2 * r2 * r2 + d.k3 * r2 * r2 * r2)
                    / (1.0 + d.k4 * r2 + d.k5 * r2 * r2 + d.k6 * r2 * r2 * r2)
            }
            Distortion::Fisheye(f) => f.theta_d(r.atan()).0,
        }
    }
}

/// A calibrated camera (OpenCV conventions: x right, y down, z forward; pixel centres at
/// integer coordinates).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Skew (OpenCV's K[0][1]); zero for nearly all cameras.
    pub skew: f64,
    pub distortion: Distortion,
    pub width_px: u32,
    pub height_px: u32,
}

impl CameraModel {
    pub fn new(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        distortion: Distortion,
        width_px: u32,
        height_px: u32,
    ) -> Self {
        Self {
            fx,
            fy,
            cx,
            cy,
            skew: 0.0,
            distortion,
            width_px,
            height_px,
        }
    }

    /// Row-major 3x3 camera matrix K.
    pub fn matrix(&self) -> [f64; 9] {
        [
            self.fx, self.skew, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0,
        ]
    }

    fn from_matrix(
        k: &[f64],
        model: Option<LensModel>,
        dist: &[f64],
        width_px: u32,
        height_px: u32,
    ) -> Result<Self, GeometryError> {
        if k.len() != 9 {
            return Err(GeometryError::Invalid(format!(
                "camera_matrix has {} values, not 9",
                k.len()
            )));
        }
        if k.iter().any(|v| !v.is_finite()) || dist.iter().any(|v| !v.is_finite()) {
            return Err(GeometryError::Invalid(format!(
                "camera_matrix {k:?} / distortion {dist:?}: a value is not a number"
            )));
        }
        if k[0] <= 0.0 || k[4] <= 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(GeometryError::Invalid(format!(
                "camera_matrix {k:?} is not a pinhole matrix"
            )));
        }
        if width_px == 0 || height_px == 0 {
            return Err(GeometryError::Invalid(format!(
                "image size {width_px}x{height_px}: both must be > 0"
            )));
        }
        Ok(Self {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            skew: k[1],
            distortion: match model {
                Some(model) => Distortion::for_model(model, dist)?,
                None => Distortion::from_slice(dist)?,
            },
            width_px,
            height_px,
        })
    }

    /// Pixel of a point in camera coordinates (metres or mm alike), with d(pixel)/d(point).
    pub fn project_with_jacobian(
        &self,
        p: &Vector3<f64>,
    ) -> Result<(Point2<f64>, Matrix2x3<f64>), GeometryError> {
        if p.z <= 0.0 {
            return Err(GeometryError::BehindCamera);
        }
        let iz = 1.0 / p.z;
        let (x, y) = (p.x * iz, p.y * iz);
        let (d, jd) = self.distortion.apply(x, y);
        let u = self.fx * d.x + self.skew * d.y + self.cx;
        let v = self.fy * d.y + self.cy;
        let jk = Matrix2::new(self.fx, self.skew, 0.0, self.fy);
        let jn = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz);
        Ok((Point2::new(u, v), jk * jd * jn))
    }

    pub fn project(&self, p: &Vector3<f64>) -> Result<Point2<f64>, GeometryError> {
        self.project_with_jacobian(p).map(|(px, _)| px)
    }

    /// Undistorted normalised coordinates (x/z, y/z) of a pixel.
    pub fn normalize(&self, px: &Point2<f64>) -> Result<Vector2<f64>, GeometryError> {
        let yd = (px.y - self.cy) / self.fy;
        let xd = (px.x - self.cx - self.skew * yd) / self.fx;
        self.distortion.remove(xd, yd)
    }

    /// Unit ray (camera frame) through a pixel.
    pub fn back_project(&self, px: &Point2<f64>) -> Result<Vector3<f64>, GeometryError> {
        let n = self.normalize(px)?;
        Ok(Vector3::new(n.x, n.y, 1.0).normalize())
    }

    /// Reads OpenCV FileStorage YAML (`camera_matrix`, `distortion_coefficients`, as
    /// `samples/cpp/calibration.cpp` writes) or ROS `camera_info` YAML.
    pub fn from_yaml(text: &str) -> Result<Self, GeometryError> {
        let doc = yaml::Doc::parse(text)?;
        let k = doc.matrix("camera_matrix")?;
        // OpenCV's sample, older OpenCV tools and ROS name the coefficients differently.
        let dist_key = ["distortion_coefficients", "dist_coeffs", "D"]
            .into_iter()
            .find(|k| doc.has(k))
            .unwrap_or("distortion_coefficients");
        let dist = doc.matrix(dist_key)?;
        let width = doc
            .scalar("image_width")?
            .parse::<u32>()
            .map_err(|e| yaml::field_err("image_width", e))?;
        let height = doc
            .scalar("image_height")?
            .parse::<u32>()
            .map_err(|e| yaml::field_err("image_height", e))?;
        // Without a `distortion_model` the coefficients are OpenCV's pinhole model's, as its
        // sample writes them; a fisheye file must say so (its 4 values read as k1 k2 p1 p2 otherwise).
        let model = match doc.scalar("distortion_model") {
            Ok(model) => Some(
                LensModel::parse(model.trim_matches('"'))
                    .map_err(|e| yaml::field_err("distortion_model", e))?,
            ),
            Err(_) => None,
        };
        Self::from_matrix(&k, model, &dist, width, height).map_err(|e| match e {
            GeometryError::Invalid(m) if m.contains("coefficients") => yaml::field_err(dist_key, m),
            e => e,
        })
    }

    pub fn load(path: &std::path::Path) -> Result<Self, GeometryError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| GeometryError::Invalid(format!("{}: {e}", path.display())))?;
        Self::from_yaml(&text)
            .map_err(|e| GeometryError::Invalid(format!("{}: {e}", path.display())))
    }

    /// OpenCV FileStorage YAML, readable by `cv::FileStorage` and by `from_yaml`.
    pub fn to_opencv_yaml(&self, extra: &[(&str, String)]) -> String {
        let mut out = String::from("%YAML:1.0\n---\n");
        out += &format!(
            "image_width: {}\nimage_height: {}\n",
            self.width_px, self.height_px
        );
        for (key, value) in extra {
            out += &format!("{key}: {value}\n");
        }
        out += &format!(
            "distortion_model: {}\n",
            self.distortion.model().file_name()
        );
        out += &yaml::opencv_matrix("camera_matrix", 3, 3, &self.matrix());
        let d = self.distortion.to_vec();
        out += &yaml::opencv_matrix("distortion_coefficients", d.len(), 1, &d);
        out
    }

    /// ROS `camera_info` YAML (`camera_calibration_parsers` layout).
    pub fn to_ros_yaml(&self, camera_name: &str) -> String {
        let d = self.distortion.to_vec();
        let model = self.distortion.model().file_name();
        let list = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:e}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let k = self.matrix();
        let p = [
            k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        format!(
            "image_width: {}\nimage_height: {}\ncamera_name: {camera_name}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]\ndistortion_model: {model}\ndistortion_coefficients:\n  rows: 1\n  cols: {}\n  data: [{}]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}]\n",
            self.width_px,
            self.height_px,
            list(&k),
            d.len(),
            list(&d),
            list(&p)
        )
    }
}

/// The true camera's rays on a grid of 64 columns over the image, with their pixels.
fn grid_rays(truth: &CameraModel) -> Vec<(Point2<f64>, Vector3<f64>)> {
    let (w, h) = (f64::from(truth.width_px), f64::from(truth.height_px));
    let step = w / 64.0;
    let mut rays = Vec::new();
    let mut y = 0.0;
    while y <= h - 1.0 {
        let mut x = 0.0;
        while x <= w - 1.0 {
            let px = Point2::new(x, y);
            if let Ok(ray) = truth.back_project(&px) {
                rays.push((px, ray));
            }
            x += step;
        }
        y += step;
    }
    rays
}

/// How far `other` images the rays `truth` sees on a grid of 64 columns over the image, px (a
/// ray it cannot image counts as infinitely far): as it stands, and after the rotation of the
/// camera that best explains the difference (Gauss–Newton on its three angles), which is what
/// extrinsics solved through `other` take up (a principal point a pixel off is nearly such a
/// turn).
pub fn imaging_errors(truth: &CameraModel, other: &CameraModel) -> (Vec<f64>, Vec<f64>) {
    let rays = grid_rays(truth);
    let errors = |rotation: &Rotation3<f64>| -> Vec<f64> {
        rays.iter()
            .map(|(px, ray)| {
                other
                    .project(&(rotation * ray))
                    .map_or(f64::INFINITY, |p| (p - px).norm())
            })
            .collect()
    };
    let mut rotation = Rotation3::identity();
    for _ in 0..10 {
        let (mut jtj, mut jtr) = (Matrix3::<f64>::zeros(), Vector3::<f64>::zeros());
        for (px, ray) in &rays {
            let q = rotation * ray;
            let Ok((p, j)) = other.project_with_jacobian(&q) else {
                continue;
            };
            // d(exp(δ) q)/dδ = −[q]×.
            let jr = j * -q.cross_matrix();
            jtj += jr.transpose() * jr;
            jtr += jr.transpose() * (p - px);
        }
        let Some(step) = jtj.try_inverse().map(|m| -(m * jtr)) else {
            break;
        };
        rotation = Rotation3::new(step) * rotation;
        if step.norm() < 1e-12 {
            break;
        }
    }
    (errors(&Rotation3::identity()), errors(&rotation))
}

/// Just enough YAML for camera files: top-level scalars and matrices with a `data: [...]` list.
pub mod yaml {
    use crate::GeometryError;

    pub struct Doc<'a> {
        lines: Vec<&'a str>,
    }

    pub fn field_err(field: &str, e: impl std::fmt::Display) -> GeometryError {
        GeometryError::Invalid(format!("field `{field}`: {e}"))
    }

    impl<'a> Doc<'a> {
        pub fn parse(text: &'a str) -> Result<Self, GeometryError> {
            Ok(Self {
                lines: text.lines().collect(),
            })
        }

        fn top_level(&self, key: &str) -> Option<usize> {
            let prefix = format!("{key}:");
            self.lines.iter().position(|l| l.starts_with(&prefix))
        }

        pub fn has(&self, key: &str) -> bool {
            self.top_level(key).is_some()
        }

        pub fn scalar(&self, key: &str) -> Result<&'a str, GeometryError> {
            let i = self
                .top_level(key)
                .ok_or_else(|| field_err(key, "missing"))?;
            let value = self.lines[i][key.len() + 1..].trim();
            if value.is_empty() {
                return Err(field_err(key, "is not a scalar"));
            }
            Ok(value)
        }

        /// The `data` list of a top-level matrix block, checked against its rows x cols.
        pub fn matrix(&self, key: &str) -> Result<Vec<f64>, GeometryError> {
            let start = self
                .top_level(key)
                .ok_or_else(|| field_err(key, "missing"))?;
            let mut rows = None;
            let mut cols = None;
            let mut data = String::new();
            let mut in_data = false;
            for line in &self.lines[start + 1..] {
                if !line.starts_with(' ') && !line.trim().is_empty() && !in_data {
                    break; // next top-level key
                }
                let t = line.trim();
                if in_data {
                    data.push_str(t);
                    if t.contains(']') {
                        break;
                    }
                    continue;
                }
                if let Some(v) = t.strip_prefix("rows:") {
                    rows = v.trim().parse::<usize>().ok();
                } else if let Some(v) = t.strip_prefix("cols:") {
                    cols = v.trim().parse::<usize>().ok();
                } else if let Some(v) = t.strip_prefix("data:") {
                    data.push_str(v.trim());
                    if v.contains(']') {
                        break;
                    }
                    in_data = true;
                }
            }
            let inner = data
                .trim()
                .strip_prefix('[')
                .and_then(|d| d.split(']').next())
                .ok_or_else(|| field_err(key, "has no `data: [...]` list"))?;
            let values = inner
                .split(',')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(|s| {
                    s.parse::<f64>()
                        .map_err(|e| field_err(key, format!("`{s}`: {e}")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            if let (Some(r), Some(c)) = (rows, cols) {
                if r * c != values.len() {
                    return Err(field_err(
                        key,
                        format!("{r}x{c} but {} values", values.len()),
                    ));
                }
            }
            Ok(values)
        }
    }

    /// An `!!opencv-matrix` block as `cv::FileStorage` writes it (17 significant digits).
    pub fn opencv_matrix(key: &str, rows: usize, cols: usize, data: &[f64]) -> String {
        let values: Vec<String> = data.iter().map(|v| format!("{v:.16e}")).collect();
        format!(
            "{key}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {} ]\n",
            values.join(", ")
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LEFT: &str = "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 5.3591573396163199e+02, 0., 3.4228315473308373e+02, 0.,\n       5.3591573396163199e+02, 2.3557082909788173e+02, 0., 0., 1. ]\ndistortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n   data: [ -2.6637260909660682e-01, -3.8588898922304653e-02,\n       1.7831947042852964e-03, -2.8122100441115472e-04,\n       2.3839153080878486e-01 ]\navg_reprojection_error: 3.9259098975581364e-01\n";

    pub fn left_camera() -> CameraModel {
        CameraModel::from_yaml(LEFT).unwrap()
    }

    #[test]
    fn reads_opencv_yaml() {
        let c = left_camera();
        assert!((c.fx - 535.915_733_961_632).abs() < 1e-12);
        assert_eq!(c.cy, 235.570_829_097_881_73);
        assert_eq!(c.distortion.to_vec()[4], 0.238_391_530_808_784_86);
        assert_eq!(c.distortion.model(), LensModel::Standard);
        assert_eq!((c.width_px, c.height_px), (640, 480));
    }

    #[test]
    fn opencv_and_ros_yaml_round_trip() {
        let c = left_camera();
        assert_eq!(CameraModel::from_yaml(&c.to_opencv_yaml(&[])).unwrap(), c);
        assert_eq!(CameraModel::from_yaml(&c.to_ros_yaml("cam")).unwrap(), c);
    }

    #[test]
    fn bad_yaml_names_field() {
        let e = CameraModel::from_yaml(&LEFT.replace("rows: 5", "rows: 4")).unwrap_err();
        assert!(e.to_string().contains("distortion_coefficients"), "{e}");
        let e = CameraModel::from_yaml("image_width: 640\n").unwrap_err();
        assert!(e.to_string().contains("camera_matrix"), "{e}");
    }

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn projection_and_back_projection_round_trip() {
        for camera in cameras() {
            let mut seed = 7;
            for _ in 0..2000 {
                let px = Point2::new(lcg(&mut seed) * 640.0, lcg(&mut seed) * 480.0);
                let ray = camera.back_project(&px).unwrap();
                let depth = 0.2 + 5.0 * lcg(&mut seed);
                let back = camera.project(&(ray * depth)).unwrap();
                assert!((back - px).norm() < 1e-9, "{px} -> {back}");
            }
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        for mut camera in cameras() {
            camera.skew = 0.3;
            for p in [
                Vector3::new(0.11, -0.07, 0.6),
                Vector3::new(-0.5, 0.3, 0.4),
                Vector3::new(1e-10, 0.0, 1.0),
            ] {
                let (_, j) = camera.project_with_jacobian(&p).unwrap();
                for k in 0..3 {
                    let mut e = Vector3::zeros();
                    e[k] = 1e-7;
                    let d = (camera.project(&(p + e)).unwrap() - camera.project(&(p - e)).unwrap())
                        / 2e-7;
                    for r in 0..2 {
                        assert!(
                            (d[r] - j[(r, k)]).abs() < 1e-4 * (1.0 + d[r].abs()),
                            "{:?} at {p:?}: d{r}/d{k}: {} vs {}",
                            camera.distortion.model(),
                            d[r],
                            j[(r, k)]
                        );
                    }
                }
            }
        }
    }

    /// The left camera under each model: its own, rational, thin prism and a fisheye lens.
    fn cameras() -> Vec<CameraModel> {
        let left = left_camera();
        let Distortion::Polynomial(standard) = left.distortion else {
            unreachable!()
        };
        let rational = Polynomial {
            k4: 0.01,
            k5: -0.002,
            k6: 0.003,
            ..standard
        };
        let prism = Polynomial {
            s1: 0.002,
            s2: -0.0004,
            s3: -0.0015,
            s4: 0.0003,
            ..rational
        };
        let fisheye = Fisheye {
            k1: -0.03,
            k2: 0.004,
            k3: -0.002,
            k4: 0.0005,
        };
        [
            Distortion::Polynomial(standard),
            Distortion::Polynomial(rational),
            Distortion::Polynomial(prism),
            Distortion::Fisheye(fisheye),
        ]
        .into_iter()
        .map(|distortion| CameraModel {
            distortion,
            ..left.clone()
        })
        .collect()
    }

    #[test]
    fn every_model_round_trips_through_its_files() {
        for c in cameras() {
            let opencv = c.to_opencv_yaml(&[]);
            assert_eq!(CameraModel::from_yaml(&opencv).unwrap(), c, "{opencv}");
            assert_eq!(CameraModel::from_yaml(&c.to_ros_yaml("cam")).unwrap(), c);
            assert_eq!(
                c.distortion.to_vec().len(),
                c.distortion.model().coefficients()
            );
        }
    }

    /// A fisheye file that does not say so would be read as the pinhole's k1 k2 p1 p2: the
    /// count of coefficients must fit the model the file names.
    #[test]
    fn a_files_coefficients_must_fit_its_model() {
        let e = CameraModel::from_yaml(&LEFT.replace(
            "image_width: 640",
            "image_width: 640\ndistortion_model: equidistant",
        ))
        .unwrap_err();
        assert!(
            e.to_string().contains("distortion_coefficients") && e.to_string().contains("fisheye"),
            "{e}"
        );
        let e = CameraModel::from_yaml(&LEFT.replace(
            "image_width: 640",
            "image_width: 640\ndistortion_model: kannala",
        ))
        .unwrap_err();
        assert!(e.to_string().contains("distortion_model"), "{e}");
    }

    /// The fisheye model images a ray at θ from the axis at θd(θ) focal lengths: a ray at 80°
    /// (far past any pinhole's field) still comes back.
    #[test]
    fn a_fisheye_sees_past_a_pinholes_field() {
        let mut c = cameras().pop().unwrap();
        c.distortion = Distortion::Fisheye(Fisheye::default());
        let theta = 80f64.to_radians();
        let ray = Vector3::new(theta.sin(), 0.0, theta.cos());
        let px = c.project(&ray).unwrap();
        assert!((px.x - (c.cx + c.fx * theta)).abs() < 1e-9, "{px}");
        assert!((c.back_project(&px).unwrap() - ray).norm() < 1e-12);
        assert!(c.distortion.radial(theta.tan()) - theta < 1e-12);
    }

    /// A principal point a pixel off is nearly a turn of the camera, which the extrinsics take
    /// up; a focal length off is not.
    #[test]
    fn a_principal_point_off_is_a_turn_and_a_focal_length_off_is_not() {
        // A pinhole: the shift and the turn agree to first order (to 0.34 px in the corners of
        // this 73-degree 640x480 view).
        let truth = CameraModel {
            distortion: Distortion::default(),
            ..left_camera()
        };
        let shifted = CameraModel {
            cx: truth.cx + 1.0,
            ..truth.clone()
        };
        let (raw, turned) = imaging_errors(&truth, &shifted);
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        assert!(
            (max(&raw) - 1.0).abs() < 1e-9 && max(&turned) < 0.4,
            "{} {}",
            max(&raw),
            max(&turned)
        );
        let longer = CameraModel {
            fx: truth.fx * 1.01,
            fy: truth.fy * 1.01,
            ..truth.clone()
        };
        assert!(max(&imaging_errors(&truth, &longer).1) > 1.0);
    }

    #[test]
    fn behind_camera_is_an_error() {
        assert!(matches!(
            left_camera().project(&Vector3::new(0.0, 0.0, -1.0)),
            Err(GeometryError::BehindCamera)
        ));
    }
}
