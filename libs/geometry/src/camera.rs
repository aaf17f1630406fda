//! OpenCV's pinhole camera with its distortion model, analytic projection Jacobians, pixel
//! back-projection, and the camera files OpenCV's calibration sample and ROS write.

use crate::GeometryError;
use nalgebra::{Matrix2, Matrix2x3, Point2, Vector2, Vector3};

/// OpenCV distortion coefficients (k1, k2, p1, p2, k3, k4, k5, k6); k4..k6 are the rational
/// model's denominator, zero for the usual five-coefficient ("plumb bob") model.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
    pub k4: f64,
    pub k5: f64,
    pub k6: f64,
}

impl Distortion {
    /// From OpenCV's coefficient vector (4, 5 or 8 values).
    pub fn from_slice(c: &[f64]) -> Result<Self, GeometryError> {
        let get = |i: usize| c.get(i).copied().unwrap_or(0.0);
        match c.len() {
            0 | 4 | 5 | 8 => Ok(Self {
                k1: get(0),
                k2: get(1),
                p1: get(2),
                p2: get(3),
                k3: get(4),
                k4: get(5),
                k5: get(6),
                k6: get(7),
            }),
            n => Err(GeometryError::Invalid(format!(
                "{n} distortion coefficients: OpenCV's model takes 4, 5 or 8 (k1 k2 p1 p2 [k3 [k4 k5 k6]])"
            ))),
        }
    }

    pub fn is_rational(&self) -> bool {
        self.k4 != 0.0 || self.k5 != 0.0 || self.k6 != 0.0
    }

    /// OpenCV's coefficient vector: 5 values, or 8 for the rational model.
    pub fn to_vec(&self) -> Vec<f64> {
        let mut v = vec![self.k1, self.k2, self.p1, self.p2, self.k3];
        if self.is_rational() {
            v.extend([self.k4, self.k5, self.k6]);
        }
        v
    }

    /// Distorts normalised image coordinates; returns the distorted point and d(out)/d(in).
    pub fn apply(&self, x: f64, y: f64) -> (Vector2<f64>, Matrix2<f64>) {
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
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let dr_dx = dradial_dr2 * 2.0 * x;
        let dr_dy = dradial_dr2 * 2.0 * y;
        let j = Matrix2::new(
            radial + x * dr_dx + 2.0 * p1 * y + 6.0 * p2 * x,
            x * dr_dy + 2.0 * p1 * x + 2.0 * p2 * y,
            y * dr_dx + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + y * dr_dy + 6.0 * p1 * y + 2.0 * p2 * x,
        );
        (Vector2::new(xd, yd), j)
    }

    /// Inverts `apply` by Newton's method (OpenCV's fixed-point loop converges slower and
    /// stops at a looser tolerance). Fails where the model folds over.
    pub fn remove(&self, xd: f64, yd: f64) -> Result<Vector2<f64>, GeometryError> {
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
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, distortion: Distortion, width_px: u32, height_px: u32) -> Self {
        Self { fx, fy, cx, cy, skew: 0.0, distortion, width_px, height_px }
    }

    /// Row-major 3x3 camera matrix K.
    pub fn matrix(&self) -> [f64; 9] {
        [self.fx, self.skew, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    fn from_matrix(k: &[f64], dist: &[f64], width_px: u32, height_px: u32) -> Result<Self, GeometryError> {
        if k.len() != 9 {
            return Err(GeometryError::Invalid(format!("camera_matrix has {} values, not 9", k.len())));
        }
        if k.iter().any(|v| !v.is_finite()) || dist.iter().any(|v| !v.is_finite()) {
            return Err(GeometryError::Invalid(format!("camera_matrix {k:?} / distortion {dist:?}: a value is not a number")));
        }
        if k[0] <= 0.0 || k[4] <= 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(GeometryError::Invalid(format!("camera_matrix {k:?} is not a pinhole matrix")));
        }
        if width_px == 0 || height_px == 0 {
            return Err(GeometryError::Invalid(format!("image size {width_px}x{height_px}: both must be > 0")));
        }
        Ok(Self {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            skew: k[1],
            distortion: Distortion::from_slice(dist)?,
            width_px,
            height_px,
        })
    }

    /// Pixel of a point in camera coordinates (metres or mm alike), with d(pixel)/d(point).
    pub fn project_with_jacobian(&self, p: &Vector3<f64>) -> Result<(Point2<f64>, Matrix2x3<f64>), GeometryError> {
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
        let width = doc.scalar("image_width")?.parse::<u32>().map_err(|e| yaml::field_err("image_width", e))?;
        let height = doc.scalar("image_height")?.parse::<u32>().map_err(|e| yaml::field_err("image_height", e))?;
        if let Ok(model) = doc.scalar("distortion_model") {
            let model = model.trim_matches('"');
            if !matches!(model, "plumb_bob" | "rational_polynomial") {
                return Err(GeometryError::Invalid(format!(
                    "distortion_model `{model}`: only plumb_bob and rational_polynomial are OpenCV's model"
                )));
            }
        }
        Self::from_matrix(&k, &dist, width, height)
    }

    pub fn load(path: &std::path::Path) -> Result<Self, GeometryError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| GeometryError::Invalid(format!("{}: {e}", path.display())))?;
        Self::from_yaml(&text).map_err(|e| GeometryError::Invalid(format!("{}: {e}", path.display())))
    }

    /// OpenCV FileStorage YAML, readable by `cv::FileStorage` and by `from_yaml`.
    pub fn to_opencv_yaml(&self, extra: &[(&str, String)]) -> String {
        let mut out = String::from("%YAML:1.0\n---\n");
        out += &format!("image_width: {}\nimage_height: {}\n", self.width_px, self.height_px);
        for (key, value) in extra {
            out += &format!("{key}: {value}\n");
        }
        out += &yaml::opencv_matrix("camera_matrix", 3, 3, &self.matrix());
        let d = self.distortion.to_vec();
        out += &yaml::opencv_matrix("distortion_coefficients", d.len(), 1, &d);
        out
    }

    /// ROS `camera_info` YAML (`camera_calibration_parsers` layout).
    pub fn to_ros_yaml(&self, camera_name: &str) -> String {
        let d = self.distortion.to_vec();
        let model = if d.len() == 8 { "rational_polynomial" } else { "plumb_bob" };
        let list = |v: &[f64]| v.iter().map(|x| format!("{x:e}")).collect::<Vec<_>>().join(", ");
        let k = self.matrix();
        let p = [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0];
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
            Ok(Self { lines: text.lines().collect() })
        }

        fn top_level(&self, key: &str) -> Option<usize> {
            let prefix = format!("{key}:");
            self.lines.iter().position(|l| l.starts_with(&prefix))
        }

        pub fn has(&self, key: &str) -> bool {
            self.top_level(key).is_some()
        }

        pub fn scalar(&self, key: &str) -> Result<&'a str, GeometryError> {
            let i = self.top_level(key).ok_or_else(|| field_err(key, "missing"))?;
            let value = self.lines[i][key.len() + 1..].trim();
            if value.is_empty() {
                return Err(field_err(key, "is not a scalar"));
            }
            Ok(value)
        }

        /// The `data` list of a top-level matrix block, checked against its rows x cols.
        pub fn matrix(&self, key: &str) -> Result<Vec<f64>, GeometryError> {
            let start = self.top_level(key).ok_or_else(|| field_err(key, "missing"))?;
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
                .map(|s| s.parse::<f64>().map_err(|e| field_err(key, format!("`{s}`: {e}"))))
                .collect::<Result<Vec<_>, _>>()?;
            if let (Some(r), Some(c)) = (rows, cols) {
                if r * c != values.len() {
                    return Err(field_err(key, format!("{r}x{c} but {} values", values.len())));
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
        assert_eq!(c.distortion.k3, 0.238_391_530_808_784_86);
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
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn projection_and_back_projection_round_trip() {
        let mut rational = left_camera();
        rational.distortion.k4 = 0.01;
        rational.distortion.k5 = -0.002;
        rational.distortion.k6 = 0.003;
        for camera in [left_camera(), rational] {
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
        let mut camera = left_camera();
        camera.distortion.k4 = 0.02;
        camera.skew = 0.3;
        let p = Vector3::new(0.11, -0.07, 0.6);
        let (_, j) = camera.project_with_jacobian(&p).unwrap();
        for k in 0..3 {
            let mut e = Vector3::zeros();
            e[k] = 1e-7;
            let d = (camera.project(&(p + e)).unwrap() - camera.project(&(p - e)).unwrap()) / 2e-7;
            for r in 0..2 {
                assert!((d[r] - j[(r, k)]).abs() < 1e-4 * (1.0 + d[r].abs()), "d{r}/d{k}: {} vs {}", d[r], j[(r, k)]);
            }
        }
    }

    #[test]
    fn behind_camera_is_an_error() {
        assert!(matches!(left_camera().project(&Vector3::new(0.0, 0.0, -1.0)), Err(GeometryError::BehindCamera)));
    }
}
