//! Typed port handles: a stage declares each port once, as a constant carrying its name and its
//! message type, builds its `INPUTS` and `OUTPUTS` from them, and uses the same constant in its
//! handler (`sample.get(&DETECTIONS)?`, `ctx.send_to(&POSE, &pose)?`). No index constants: a
//! sample is matched to its handler by the port it came in on, and the compiler checks that the
//! handler's type is the port's.
//!
//! ```ignore
//! const DETECTIONS: Input<MarkerDetections> = Input::new("detections");
//! const POSE: Output<RobotPose> = Output::new("robot_pose");
//! const INPUTS: &'static [PortSpec] = &[DETECTIONS.spec()];
//! const OUTPUTS: &'static [PortSpec] = &[POSE.spec()];
//! ```

use crate::stage::PortSpec;
use sgloc_msgs::Message;
use std::marker::PhantomData;

/// An input port carrying messages `M`.
pub struct Input<M> {
    pub name: &'static str,
    message: PhantomData<fn() -> M>,
}

impl<M: Message> Input<M> {
    pub const fn new(name: &'static str) -> Self {
        Self {
            name,
            message: PhantomData,
        }
    }

    /// The port's spec (with `.optional()`, `.side()` and the rest as needed).
    pub const fn spec(&self) -> PortSpec {
        PortSpec::message::<M>(self.name)
    }
}

/// An output port carrying messages `M`.
pub struct Output<M> {
    pub name: &'static str,
    message: PhantomData<fn() -> M>,
}

impl<M: Message> Output<M> {
    pub const fn new(name: &'static str) -> Self {
        Self {
            name,
            message: PhantomData,
        }
    }

    pub const fn spec(&self) -> PortSpec {
        PortSpec::message::<M>(self.name)
    }
}

/// An input port carrying camera frames.
pub struct FramesIn {
    pub name: &'static str,
}

impl FramesIn {
    pub const fn new(name: &'static str) -> Self {
        Self { name }
    }

    pub const fn spec(&self) -> PortSpec {
        PortSpec::frames(self.name)
    }
}

/// An output port carrying camera frames.
pub struct FramesOut {
    pub name: &'static str,
}

impl FramesOut {
    pub const fn new(name: &'static str) -> Self {
        Self { name }
    }

    pub const fn spec(&self) -> PortSpec {
        PortSpec::frames(self.name)
    }
}
