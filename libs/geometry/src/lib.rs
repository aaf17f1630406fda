//! Geometry and estimation core of sgloc, pure Rust over nalgebra and faer: the camera model,
//! Levenberg–Marquardt, extrinsics, the tube sheet and snapping, the claws' consistency check
//! and the robot's kinematics. No IPC and no OpenCV types, so every stage (and any other robot
//! process) can use it and it is tested on its own.
//!
//! Frames: the world is the tube sheet (x, y in its plane, mm; z = 0 on the sheet, positive
//! into the tubes); the camera is OpenCV's (x right, y down, z forward). `camera_from_world`
//! takes world points into the camera frame.

pub mod camera;
pub mod claw;
pub mod consistency;
pub mod csv;
pub mod extrinsics;
pub mod lm;
pub mod numbering;
pub mod pose;
pub mod registration;
pub mod robot;
pub mod site;
pub mod tubesheet;

pub use camera::{CameraModel, Distortion, Fisheye, LensModel, Polynomial};
pub use pose::{solve_pnp, PnpOptions, Pose, PoseSolution};
pub use tubesheet::{Snap, TubeId, TubeSheet};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("{0}")]
    Invalid(String),
    #[error("numerical failure: {0}")]
    Numerical(String),
    #[error("point is behind the camera")]
    BehindCamera,
}
