//! One marker rendered alone at a chosen size, roll, obliquity and place in the image, with
//! its true corners: what the corner-accuracy report (`sgloc corners`) and the detector's
//! tests measure detected corners against. The marker is drawn by the chamber's renderer
//! (its supersampling, lens, blur, noise), in front of a grey wall.

use crate::plan::MarkerPlacement;
use crate::render::{render, Frame, Lighting, RayGrid};
use crate::scenario::RenderSpec;
use crate::scene::{marker_plate, Background, Scene, Texture};
use anyhow::{anyhow, Result};
use nalgebra::{Point2, Point3, Rotation3, Unit, Vector3};
use sgloc_geometry::{CameraModel, Pose};

/// Where and how the marker is seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerView {
    /// The black square's mean side in the image, px.
    pub side_px: f64,
    /// The marker turned about its normal, degrees (0: its top edge along the image's rows).
    pub roll_deg: f64,
    /// The angle between the marker's normal and the line of sight, degrees.
    pub obliquity_deg: f64,
    /// The direction in the marker's plane about which it is tilted, degrees from its x axis.
    pub tilt_axis_deg: f64,
    /// The marker's centre in the image, px.
    pub centre_px: [f64; 2],
    /// How bright the white quiet zone reads lit head-on, of full scale (the exposure is set
    /// to it wherever the marker is: a near marker under the camera's lamp would otherwise
    /// clip, and a clipped edge lies).
    pub white_level: f64,
}

/// A rendered view and the marker's true corners (TL, TR, BR, BL as printed, OpenCV's order).
pub struct RenderedMarker {
    pub frame: Frame,
    pub corners_px: [[f64; 2]; 4],
}

/// Renders `texture` (a marker's cells with its quiet zone, `crate::scene::marker_texture`)
/// of `size_mm` as `view` says, through `camera`. `key` seeds the noise.
pub fn render_marker(
    camera: &CameraModel,
    grid: &RayGrid,
    spec: &RenderSpec,
    texture: &Texture,
    size_mm: f64,
    view: &MarkerView,
    key: u64,
) -> Result<RenderedMarker> {
    let ray = camera
        .back_project(&Point2::new(view.centre_px[0], view.centre_px[1]))
        .map_err(|e| anyhow!("marker centre {:?}: {e}", view.centre_px))?;
    // Facing the camera, its x along the image's rows and its y up the image; then rolled
    // about its normal, then tilted about an axis in its plane.
    let normal = -ray;
    let x0 = (Vector3::x() - ray * ray.x).normalize();
    let y0 = normal.cross(&x0);
    let roll = Rotation3::from_axis_angle(&Unit::new_normalize(normal), view.roll_deg.to_radians());
    let (x1, y1) = (roll * x0, roll * y0);
    let axis =
        x1 * view.tilt_axis_deg.to_radians().cos() + y1 * view.tilt_axis_deg.to_radians().sin();
    let tilt =
        Rotation3::from_axis_angle(&Unit::new_normalize(axis), view.obliquity_deg.to_radians());
    let (x, y, normal) = (tilt * x1, tilt * y1, tilt * normal);
    let placement = |distance_mm: f64| MarkerPlacement {
        claw: 1,
        marker_id: 0,
        centre: Point3::from(ray * distance_mm),
        x,
        y,
        normal,
        size_mm,
    };
    let project = |m: &MarkerPlacement| -> Result<[[f64; 2]; 4]> {
        let mut out = [[0.0; 2]; 4];
        for (k, c) in m.corners().iter().enumerate() {
            let p = camera
                .project(&c.coords)
                .map_err(|e| anyhow!("marker corner {k}: {e}"))?;
            out[k] = [p.x, p.y];
        }
        Ok(out)
    };
    let side = |c: &[[f64; 2]; 4]| {
        (0..4)
            .map(|k| (c[k][0] - c[(k + 1) % 4][0]).hypot(c[k][1] - c[(k + 1) % 4][1]))
            .sum::<f64>()
            / 4.0
    };
    // The distance that gives the side asked for (a few rescalings: the lens is not a pinhole).
    let mut distance = camera.fx * size_mm / view.side_px;
    for _ in 0..4 {
        distance *= side(&project(&placement(distance))?) / view.side_px;
    }
    let marker = placement(distance);
    let corners_px = project(&marker)?;
    let scene = Scene::new(
        vec![marker_plate(&marker, texture.clone())],
        vec![],
        Background::Wall {
            albedo: 0.3,
            distance_mm: 2.0 * distance + 500.0,
        },
    );
    let o = spec.lamp_offset_mm;
    let irradiance = (1500.0 / distance).powi(2) + spec.ambient;
    let spec = RenderSpec {
        exposure: view.white_level / (f64::from(crate::scene::albedo::MARKER_WHITE) * irradiance),
        ..spec.clone()
    };
    let spec = &spec;
    let lighting = Lighting {
        lamp: Point3::new(o[0], o[1], o[2]),
        ambient: spec.ambient,
        reference_mm: 1500.0,
    };
    let camera_from_world = Pose {
        rotation: Rotation3::identity(),
        translation: Vector3::zeros(),
    };
    let frame = render(&scene, grid, &camera_from_world, spec, &lighting, key);
    Ok(RenderedMarker { frame, corners_px })
}
