//! A marker's corners from its four edges: each edge found to a fraction of a pixel along
//! profiles across it, a line fitted through them, the corners where the lines meet; and a
//! marker followed from frame to frame by its edges alone.

use crate::grey::GreyView;
use crate::pattern::MarkerPattern;

/// Steps along an edge profile, px.
const PROFILE_STEP: f64 = 0.25;
/// The longest profile: a reach of 4 px each side.
const MAX_PROFILE: usize = 33;
/// Profiles across one edge at most: plenty for a line fit, in a fixed buffer (the tracked
/// path allocates nothing per frame).
const MAX_EDGE_SAMPLES: usize = 96;

/// Where the intensity crosses halfway between the dark inside and the light outside, along
/// the outward normal `n` through `q`: the edge's position to a fraction of a pixel. `reach`
/// bounds the profile so it stays within the marker's border cell and its quiet zone.
fn edge_crossing(view: &GreyView, q: [f64; 2], n: [f64; 2], reach: f64) -> Option<[f64; 2]> {
    let steps = ((2.0 * reach / PROFILE_STEP).round() as usize).min(MAX_PROFILE - 1);
    let mut profile = [(0.0, 0.0); MAX_PROFILE];
    // A straight profile is inside the image when both its ends are: one check for all of it.
    let last = -reach + steps as f64 * PROFILE_STEP;
    if !(view.contains(q[0] - n[0] * reach, q[1] - n[1] * reach)
        && view.contains(q[0] + n[0] * last, q[1] + n[1] * last))
    {
        return None;
    }
    for (k, slot) in profile.iter_mut().enumerate().take(steps + 1) {
        let s = -reach + k as f64 * PROFILE_STEP;
        *slot = (s, view.at_inside(q[0] + n[0] * s, q[1] + n[1] * s));
    }
    let profile = &profile[..=steps];
    let end = (0.75 / PROFILE_STEP) as usize + 1;
    let dark = profile[..end].iter().map(|p| p.1).sum::<f64>() / end as f64;
    let light = profile[profile.len() - end..]
        .iter()
        .map(|p| p.1)
        .sum::<f64>()
        / end as f64;
    if light - dark < 12.0 {
        return None; // no edge here: covered, or too little contrast
    }
    let mid = (dark + light) / 2.0;
    let k = profile
        .windows(2)
        .position(|w| w[0].1 < mid && w[1].1 >= mid)?;
    // One crossing only: a second edge in the profile means it is not a clean marker edge.
    if profile[k + 1..]
        .windows(2)
        .any(|w| w[0].1 >= mid && w[1].1 < mid)
    {
        return None;
    }
    let (a, b) = (profile[k], profile[k + 1]);
    let s = a.0 + (mid - a.1) / (b.1 - a.1) * (b.0 - a.0);
    Some([q[0] + n[0] * s, q[1] + n[1] * s])
}

/// A line through `points` by total least squares: (centroid, unit direction, rms distance).
fn fit_line(points: &[[f64; 2]]) -> Option<([f64; 2], [f64; 2], f64)> {
    if points.len() < 5 {
        return None;
    }
    let n = points.len() as f64;
    let c = [
        points.iter().map(|p| p[0]).sum::<f64>() / n,
        points.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let d = [angle.cos(), angle.sin()];
    let rms = (points
        .iter()
        .map(|p| ((p[0] - c[0]) * -d[1] + (p[1] - c[1]) * d[0]).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Some((c, d, rms))
}

/// One pass over a marker's outer edges from its `current` corners: each edge located along
/// profiles across it (at least `min_found` of them must find it) and a line fitted, the
/// corners taken where adjacent lines meet.
fn edge_pass(view: &GreyView, current: &[[f64; 2]; 4], min_found: f64) -> Option<[[f64; 2]; 4]> {
    let centre = [
        current.iter().map(|c| c[0]).sum::<f64>() / 4.0,
        current.iter().map(|c| c[1]).sum::<f64>() / 4.0,
    ];
    let mut lines = [([0.0; 2], [0.0; 2]); 4];
    let mut points = [[0.0; 2]; MAX_EDGE_SAMPLES];
    for (k, line) in lines.iter_mut().enumerate() {
        let (p0, p1) = (current[k], current[(k + 1) % 4]);
        let len = (p1[0] - p0[0]).hypot(p1[1] - p0[1]);
        if len < 8.0 {
            return None;
        }
        let t = [(p1[0] - p0[0]) / len, (p1[1] - p0[1]) / len];
        let mut n = [t[1], -t[0]];
        let mid = [(p0[0] + p1[0]) / 2.0, (p0[1] + p1[1]) / 2.0];
        if (mid[0] - centre[0]) * n[0] + (mid[1] - centre[1]) * n[1] < 0.0 {
            n = [-n[0], -n[1]];
        }
        // The border and the quiet zone are each one cell (a 4x4..7x7 marker: len/6..len/9).
        let reach = (len / 9.0 * 0.55).clamp(1.0, 4.0);
        let samples = ((len * 0.7).round().max(8.0) as usize).min(MAX_EDGE_SAMPLES);
        let mut found = 0;
        for i in 0..samples {
            let f = 0.15 + 0.7 * (i as f64 + 0.5) / samples as f64;
            if let Some(p) = edge_crossing(
                view,
                [p0[0] + t[0] * len * f, p0[1] + t[1] * len * f],
                n,
                reach,
            ) {
                points[found] = p;
                found += 1;
            }
        }
        if (found as f64) < min_found * samples as f64 {
            return None;
        }
        let (c, d, rms) = fit_line(&points[..found])?;
        if rms > 0.5 {
            return None;
        }
        *line = (c, d);
    }
    let mut corners = [[0.0; 2]; 4];
    for (k, corner) in corners.iter_mut().enumerate() {
        // Corner k joins the edge ending at it (k − 1) and the one starting at it (k).
        let (a, b) = (lines[(k + 3) % 4], lines[k]);
        let det = a.1[0] * -b.1[1] + b.1[0] * a.1[1];
        if det.abs() < 1e-6 {
            return None;
        }
        let (rx, ry) = (b.0[0] - a.0[0], b.0[1] - a.0[1]);
        let s = (rx * -b.1[1] + b.1[0] * ry) / det;
        *corner = [a.0[0] + a.1[0] * s, a.0[1] + a.1[1] * s];
    }
    Some(corners)
}

fn corner_distance(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|k| (a[k][0] - b[k][0]).hypot(a[k][1] - b[k][1]))
        .fold(0.0, f64::max)
}

/// Edge passes from `start` until the corners settle (the lines' fixed point, whatever the
/// start: full-frame and tracked detection end on the same corners); `None` if a pass fails,
/// they do not settle, or a corner ends more than `max_move_px` from `start`.
fn settle_edges(
    view: &GreyView,
    start: &[[f64; 2]; 4],
    min_found: f64,
    max_move_px: f64,
) -> Option<[[f64; 2]; 4]> {
    const SETTLED_PX: f64 = 5e-3;
    const MAX_PASSES: usize = 8;
    let mut current = *start;
    for _ in 0..MAX_PASSES {
        let next = edge_pass(view, &current, min_found)?;
        let change = corner_distance(&next, &current);
        current = next;
        if corner_distance(&current, start) > max_move_px {
            return None;
        }
        if change < SETTLED_PX {
            return Some(current);
        }
    }
    // Still moving after the last pass: only a hundredth of a pixel is close enough.
    (corner_distance(&edge_pass(view, &current, min_found)?, &current) < 1e-2).then_some(current)
}

/// Refines a marker's four corners (OpenCV order, clockwise in the image) from its outer
/// edges; `None` when an edge cannot be measured (the caller keeps the corners it had).
/// A refinement that moves a corner by more than 2.5 px is not one: OpenCV's sub-pixel step
/// sometimes leaves a corner where the contour put it, on the pixel grid (1.3 px off on a
/// 40 px marker at 45 degrees in the default session's first frame), which 1.5 px did not
/// leave room to correct; the next edge, a cell in, is more than 4 px away at 24 px markers.
pub fn refine_edges(view: &GreyView, corners: &[[f64; 2]; 4]) -> Option<[[f64; 2]; 4]> {
    settle_edges(view, corners, 0.5, 2.5)
}

/// Follows a marker from `predicted` corners by its edges alone, without a search: edge passes
/// until the corners settle (at most `max_move_px` from the prediction), then its cells must
/// read as `pattern`. Nearly every profile must find its edge (a cable over an edge fails the
/// marker, which is then searched for as OpenCV finds markers).
pub fn track_edges(
    view: &GreyView,
    predicted: &[[f64; 2]; 4],
    pattern: &MarkerPattern,
    max_move_px: f64,
) -> Option<[[f64; 2]; 4]> {
    let corners = settle_edges(view, predicted, 0.9, max_move_px)?;
    pattern.matches(view, &corners).then_some(corners)
}
