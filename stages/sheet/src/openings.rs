//! The tube openings in a frame (OpenCV): dark, round blobs on the lighter cladding, each
//! centred to a fraction of a pixel; and what a lattice cell without an opening shows (the
//! cladding, a plug, or something in front of the sheet).

use anyhow::Result;
use nalgebra::Point2;
use opencv::core::Mat;
use opencv::prelude::*;
use serde::Deserialize;
use sgloc_geometry::registration::CellSeen;

/// A grey image borrowed as bytes (a frame in shared memory, or a decoded file).
#[derive(Clone, Copy)]
pub struct GrayView<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
}

impl<'a> GrayView<'a> {
    /// The bytes of a `CV_8UC1` Mat.
    pub fn of(mat: &'a Mat) -> Result<Self> {
        anyhow::ensure!(
            mat.typ() == opencv::core::CV_8UC1,
            "the sheet stage reads grey frames (CV_8UC1), not type {}",
            mat.typ()
        );
        let (width, height) = (mat.cols() as usize, mat.rows() as usize);
        let stride = mat.step1(0)?;
        // Safety: a Mat of `height` rows of `stride` bytes from `data()`, alive for 'a.
        let data = unsafe {
            std::slice::from_raw_parts(mat.data(), stride * height.saturating_sub(1) + width)
        };
        Ok(Self {
            data,
            width,
            height,
            stride,
        })
    }

    /// Bilinear grey level at (x, y); `None` off the image.
    pub fn sample(&self, x: f64, y: f64) -> Option<f64> {
        if !(x >= 0.0 && y >= 0.0 && x <= (self.width - 1) as f64 && y <= (self.height - 1) as f64)
        {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let p = |x: usize, y: usize| f64::from(self.data[y * self.stride + x]);
        Some(
            (p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx) * (1.0 - fy)
                + (p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx) * fy,
        )
    }

    /// Mean and standard deviation of the samples on a circle (`None` if any is off the image).
    pub fn circle(&self, centre: &Point2<f64>, radius: f64, samples: usize) -> Option<(f64, f64)> {
        let mut sum = 0.0;
        let mut sum2 = 0.0;
        for k in 0..samples {
            let t = std::f64::consts::TAU * k as f64 / samples as f64;
            let v = self.sample(centre.x + radius * t.cos(), centre.y + radius * t.sin())?;
            sum += v;
            sum2 += v * v;
        }
        let n = samples as f64;
        let mean = sum / n;
        Some((mean, (sum2 / n - mean * mean).max(0.0).sqrt()))
    }
}

/// How openings are found.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpeningSettings {
    /// The adaptive threshold's window, px (odd); 0: three opening diameters, from a first pass.
    #[serde(default)]
    pub window_px: u32,
    /// An opening is darker than its window's mean by this share of the frame's median level.
    #[serde(default = "OpeningSettings::default_contrast")]
    pub contrast: f64,
    /// Smallest opening, px of area.
    #[serde(default = "OpeningSettings::default_min_area")]
    pub min_area_px: u32,
}

impl OpeningSettings {
    fn default_contrast() -> f64 {
        0.15
    }
    fn default_min_area() -> u32 {
        12
    }
}

impl Default for OpeningSettings {
    fn default() -> Self {
        Self {
            window_px: 0,
            contrast: Self::default_contrast(),
            min_area_px: Self::default_min_area(),
        }
    }
}

/// The openings of one frame.
#[derive(Debug, Clone, Default)]
pub struct Openings {
    /// Centres, px (intensity-weighted centroids of the dark bore).
    pub centres_px: Vec<Point2<f64>>,
    /// The median opening's diameter, px.
    pub diameter_px: f64,
    /// The threshold window used, px.
    pub window_px: i32,
}

/// A dark blob of the threshold: its box and area.
#[derive(Debug, Clone, Copy)]
struct Blob {
    x: i32,
    y: i32,
    w: i32,
    h: i32,
    area: i32,
}

impl Blob {
    /// Round enough for a tube's bore seen from any angle the sheet is viewed at.
    fn is_round(&self) -> bool {
        let (w, h) = (f64::from(self.w), f64::from(self.h));
        let fill = f64::from(self.area) / (w * h);
        w.max(h) <= 2.2 * w.min(h) && (0.55..=0.92).contains(&fill)
    }
}

/// Finds the openings: an adaptive threshold (dark on its window's mean), connected
/// components, round ones of the typical size kept, each centred on its darkness at full
/// resolution. The blobs are found on the frame reduced as far as the openings stay
/// `DETECT_MIN_PX` across (a quarter of the pixels at half size): the threshold and the
/// components are most of the stage's time, and the centre comes from the full frame anyway.
pub fn find_openings(image: &Mat, settings: &OpeningSettings) -> Result<Openings> {
    let view = GrayView::of(image)?;
    let median = median_level(&view);
    let c = (settings.contrast * median).max(2.0);
    let min_area_at = |scale: i32| (settings.min_area_px / (scale * scale) as u32).max(4);
    let reduce = |from: &Mat| -> Result<Mat> {
        let mut to = Mat::default();
        opencv::imgproc::resize(
            from,
            &mut to,
            opencv::core::Size::new(0, 0),
            0.5,
            0.5,
            opencv::imgproc::INTER_AREA,
        )?;
        Ok(to)
    };
    // (scale, blobs at that scale, the openings' diameter in full-frame px)
    let (window, scale, blobs, diameter) = if settings.window_px > 0 {
        let window = settings.window_px as i32 | 1;
        let blobs = threshold_blobs(image, window, c)?;
        let d = round_blobs(&blobs, settings.min_area_px).map(|(_, d)| d);
        (window, 1, blobs, d)
    } else {
        // The openings' size first, on the frame at half size (8 to 40 px across at full
        // resolution) and at a quarter (40 px and more: a close camera or a long lens); the
        // scale with more round blobs says. Then the threshold's window is three openings
        // across, at the coarsest scale where an opening is still `DETECT_MIN_PX` across.
        let half = reduce(image)?;
        let quarter = reduce(&half)?;
        let at_half_blobs = threshold_blobs(&half, PROBE_WINDOW_PX, c)?;
        let at_quarter_blobs = threshold_blobs(&quarter, PROBE_WINDOW_PX, c)?;
        let at_half = round_blobs(&at_half_blobs, min_area_at(2)).map(|(n, d)| (n, 2.0 * d));
        let at_quarter = round_blobs(&at_quarter_blobs, min_area_at(4))
            .map(|(n, d)| (n, 4.0 * d))
            .filter(|(_, d)| *d > 40.0);
        let d = match (at_half, at_quarter) {
            (Some((n, d)), Some((m, e))) => Some(if m > n { e } else { d }),
            (Some((_, d)), None) | (None, Some((_, d))) => Some(d),
            (None, None) => None,
        };
        match d {
            Some(d) => {
                let scale = [(4, DETECT_MIN_PX[0]), (2, DETECT_MIN_PX[1])]
                    .into_iter()
                    .find(|&(s, min)| d / f64::from(s) >= min)
                    .map_or(1, |(s, _)| s);
                let window = ((3.0 * d / f64::from(scale)).round() as i32).clamp(11, 401) | 1;
                // The probe's window serves from two thirds to one and a half of it.
                let reusable = (19..=47).contains(&window);
                let blobs = match scale {
                    4 if reusable && at_quarter.is_some() => at_quarter_blobs,
                    4 => threshold_blobs(&quarter, window, c)?,
                    2 if reusable && at_half.is_some() => at_half_blobs,
                    2 => threshold_blobs(&half, window, c)?,
                    _ => threshold_blobs(image, window, c)?,
                };
                let d = round_blobs(&blobs, min_area_at(scale)).map(|(_, d)| f64::from(scale) * d);
                (window, scale, blobs, d)
            }
            None => (PROBE_WINDOW_PX, 2, at_half_blobs, None),
        }
    };
    let Some(d) = diameter else {
        return Ok(Openings {
            centres_px: Vec::new(),
            diameter_px: 0.0,
            window_px: window,
        });
    };
    // At the detection scale from here.
    let ds = d / f64::from(scale);
    let typical_area = std::f64::consts::FRAC_PI_4 * ds * ds;
    let (width, height) = (
        (view.width as i32 + scale - 1) / scale,
        (view.height as i32 + scale - 1) / scale,
    );
    let mut centres = Vec::new();
    for b in &blobs {
        let area = f64::from(b.area);
        if b.area < min_area_at(scale) as i32
            || area < 0.3 * typical_area
            || area > 2.5 * typical_area
            || !b.is_round()
        {
            continue;
        }
        // Not cut by the image's edge.
        if b.x <= 1 || b.y <= 1 || b.x + b.w >= width - 1 || b.y + b.h >= height - 1 {
            continue;
        }
        // The box at full resolution, grown past what the reduction blurred; then, about the
        // centre it gives, a disc two pixels past the bore (the box's corners take in the weld
        // crown's shading and the stains around the bore, and not symmetrically).
        let full = Blob {
            x: b.x * scale,
            y: b.y * scale,
            w: b.w * scale,
            h: b.h * scale,
            area: b.area * scale * scale,
        };
        let Some((first, level)) = dark_centroid(&view, &full, 1 + scale) else {
            continue;
        };
        // The bore's radius from the blob's area, two pixels past it.
        let radius = (f64::from(full.area) / std::f64::consts::PI).sqrt() + 2.0;
        if let Some(p) = dark_centroid_in_disc(&view, &first, radius, level) {
            centres.push(p);
        }
    }
    Ok(Openings {
        centres_px: centres,
        diameter_px: d,
        window_px: window * scale,
    })
}

/// The threshold's window while the openings' size is not known yet, px.
const PROBE_WINDOW_PX: i32 = 31;
/// The openings are found at the coarsest scale where they are at least this many px across
/// (at a quarter, at half size): at a quarter, a bore's blob loses the droplets and weld
/// crowns beside it to the reduction's blur only when it is large.
const DETECT_MIN_PX: [f64; 2] = [10.0, 6.0];

fn median_level(view: &GrayView) -> f64 {
    let mut histogram = [0u64; 256];
    for y in (0..view.height).step_by(4) {
        for x in (0..view.width).step_by(4) {
            histogram[view.data[y * view.stride + x] as usize] += 1;
        }
    }
    let total: u64 = histogram.iter().sum();
    let mut seen = 0;
    for (level, count) in histogram.iter().enumerate() {
        seen += count;
        if seen * 2 >= total {
            return level as f64;
        }
    }
    255.0
}

fn threshold_blobs(image: &Mat, window: i32, c: f64) -> Result<Vec<Blob>> {
    let mut binary = Mat::default();
    opencv::imgproc::adaptive_threshold(
        image,
        &mut binary,
        255.0,
        opencv::imgproc::ADAPTIVE_THRESH_MEAN_C,
        opencv::imgproc::THRESH_BINARY_INV,
        window,
        c,
    )?;
    let (mut labels, mut stats, mut centroids) = (Mat::default(), Mat::default(), Mat::default());
    let n = opencv::imgproc::connected_components_with_stats(
        &binary,
        &mut labels,
        &mut stats,
        &mut centroids,
        8,
        opencv::core::CV_32S,
    )?;
    // One row of CC_STAT_MAX values per component, the background first.
    let columns = opencv::imgproc::CC_STAT_MAX as usize;
    let table = stats.data_typed::<i32>()?;
    anyhow::ensure!(
        table.len() >= n as usize * columns,
        "connected components: {} stats for {n} components",
        table.len()
    );
    Ok(table
        .chunks_exact(columns)
        .take(n as usize)
        .skip(1)
        .map(|row| Blob {
            x: row[opencv::imgproc::CC_STAT_LEFT as usize],
            y: row[opencv::imgproc::CC_STAT_TOP as usize],
            w: row[opencv::imgproc::CC_STAT_WIDTH as usize],
            h: row[opencv::imgproc::CC_STAT_HEIGHT as usize],
            area: row[opencv::imgproc::CC_STAT_AREA as usize],
        })
        .collect())
}

/// How many round blobs there are and their median diameter, px (`None`: too few to say).
fn round_blobs(blobs: &[Blob], min_area: u32) -> Option<(usize, f64)> {
    let mut areas: Vec<i32> = blobs
        .iter()
        .filter(|b| b.area >= min_area as i32 && b.is_round())
        .map(|b| b.area)
        .collect();
    if areas.len() < 20 {
        return None;
    }
    areas.sort_unstable();
    Some((
        areas.len(),
        (4.0 * f64::from(areas[areas.len() / 2]) / std::f64::consts::PI).sqrt(),
    ))
}

/// The centre of a blob's darkness below the level around it: each pixel of its box (grown by
/// `grow`) weighs by how much darker it is than the box's border, so an edge pixel counts by
/// the share of the bore it holds.
fn dark_centroid(view: &GrayView, b: &Blob, grow: i32) -> Option<(Point2<f64>, f64)> {
    let (x0, y0) = ((b.x - grow).max(0) as usize, (b.y - grow).max(0) as usize);
    let (x1, y1) = (
        ((b.x + b.w + grow) as usize).min(view.width),
        ((b.y + b.h + grow) as usize).min(view.height),
    );
    let p = |x: usize, y: usize| f64::from(view.data[y * view.stride + x]);
    let mut border = 0.0;
    let mut count = 0.0;
    for x in x0..x1 {
        border += p(x, y0) + p(x, y1 - 1);
        count += 2.0;
    }
    for y in y0 + 1..y1 - 1 {
        border += p(x0, y) + p(x1 - 1, y);
        count += 2.0;
    }
    let level = border / count;
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in y0..y1 {
        for x in x0..x1 {
            let w = (level - p(x, y)).max(0.0);
            sw += w;
            sx += w * x as f64;
            sy += w * y as f64;
        }
    }
    (sw > 0.0).then(|| (Point2::new(sx / sw, sy / sw), level))
}

/// The centre of the darkness below `level` within `radius` of `around` (the pixels whose
/// centres are within it): a window as symmetric about the bore as the first centre is near it.
fn dark_centroid_in_disc(
    view: &GrayView,
    around: &Point2<f64>,
    radius: f64,
    level: f64,
) -> Option<Point2<f64>> {
    let (x0, y0) = (
        (around.x - radius).floor().max(0.0) as usize,
        (around.y - radius).floor().max(0.0) as usize,
    );
    let (x1, y1) = (
        ((around.x + radius).ceil() as usize + 1).min(view.width),
        ((around.y + radius).ceil() as usize + 1).min(view.height),
    );
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in y0..y1 {
        let dy = y as f64 - around.y;
        for x in x0..x1 {
            let dx = x as f64 - around.x;
            if dx * dx + dy * dy > radius * radius {
                continue;
            }
            let w = (level - f64::from(view.data[y * view.stride + x])).max(0.0);
            sw += w;
            sx += w * x as f64;
            sy += w * y as f64;
        }
    }
    (sw > 0.0).then(|| Point2::new(sx / sw, sy / sw))
}

/// A proud plug's head seen at `centre`: the middle of a bore's disc (half its radius) even and
/// brighter than the cladding around (machined metal), or clipped where the cladding is not,
/// and a disc: darker all round it, half a bore's radius past its edge (the plug's side, the
/// sheet behind; not the robot's plate or a marker's white border, bright on past it). The
/// ring at the cladding's level is not asked for: about a head off the sheet it takes in the
/// plug's side.
pub fn is_plug_head(
    view: &GrayView,
    centre: &Point2<f64>,
    bore_radius_px: f64,
    cladding_level: f64,
) -> bool {
    if cladding_level.is_nan() || cladding_level <= 0.0 || cladding_level >= SATURATED_DN {
        return false;
    }
    let (Some((disc, spread)), Some(middle)) = (
        view.circle(centre, 0.5 * bore_radius_px, 8),
        view.sample(centre.x, centre.y),
    ) else {
        return false;
    };
    let disc = 0.5 * (disc + middle);
    let bright = if disc >= SATURATED_DN {
        cladding_level < 0.8 * SATURATED_DN
    } else {
        spread < 0.12 * cladding_level && disc / cladding_level > 1.18
    };
    let around = 1.5 * bore_radius_px;
    bright
        && (0..16).all(|k| {
            let (sin, cos) = (f64::from(k) * std::f64::consts::TAU / 16.0).sin_cos();
            view.sample(centre.x + around * cos, centre.y + around * sin)
                .is_some_and(|v| v < HEAD_EDGE * disc)
        })
}

/// Past a plug head's edge the image is at most this share of the head's level.
const HEAD_EDGE: f64 = 0.9;

/// Grey levels this bright are taken as clipped.
const SATURATED_DN: f64 = 245.0;

/// What a cell without an opening shows, from its disc and the ring of cladding around it
/// against the cladding level of the openings near it: the cladding (no tube), a plug
/// (lighter than the cladding, cladding around), or `None` (something in front of the sheet,
/// off the image, clipped, or not clear).
pub fn classify_cell(
    view: &GrayView,
    centre: &Point2<f64>,
    bore_radius_px: f64,
    cladding_radius_px: f64,
    cladding_level: f64,
) -> Option<CellSeen> {
    if cladding_level.is_nan() || cladding_level <= 0.0 {
        return None;
    }
    let (disc, disc_spread) = view.circle(centre, 0.5 * bore_radius_px, 8)?;
    let (middle, _) = view.sample(centre.x, centre.y).map(|v| (v, 0.0))?;
    let (ring, ring_spread) = view.circle(centre, cladding_radius_px, 16)?;
    let disc = 0.5 * (disc + middle);
    // At the sensor's clipping every bright surface is the same grey: a robot's plate there
    // would read as cladding. A disc clipped inside a ring of cladding well below it is a plug
    // brighter than the sensor's range (bright machined metal under the lamp).
    if ring.max(cladding_level) >= SATURATED_DN {
        return None;
    }
    let (d, r) = (disc / cladding_level, ring / cladding_level);
    let uniform = (disc_spread < 0.12 * cladding_level || disc >= SATURATED_DN)
        && ring_spread < 0.2 * cladding_level;
    if !uniform || (r - 1.0).abs() > 0.2 {
        return None;
    }
    if disc >= SATURATED_DN {
        (cladding_level < 0.8 * SATURATED_DN).then_some(CellSeen::Plugged)
    } else if (d - 1.0).abs() < 0.15 {
        Some(CellSeen::Empty)
    } else if d > 1.18 {
        Some(CellSeen::Plugged)
    } else {
        None
    }
}
