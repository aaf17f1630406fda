//! Typed port handles: a stage declares each port once, as a constant carrying its name and its
//! message type, builds its `INPUTS` and `OUTPUTS` from them, declares its inputs enum over
//! them (`inputs!`), and uses the same constants to send (`ctx.send_to(&POSE, &pose)?`) and to
//! ask for a connection (`ctx.has_input(&GAIT)`). No index constants: a sample is matched to
//! its variant by the port it came in on, and the compiler checks that the variant's type is the
//! port's and that every input has its variant.
//!
//! ```
//! use sgloc_msgs::{MarkerDetections, RobotPose};
//! use sgloc_runtime::handles::{Input, Output};
//! use sgloc_runtime::PortSpec;
//!
//! const DETECTIONS: Input<MarkerDetections> = Input::new("detections");
//! const POSE: Output<RobotPose> = Output::new("robot_pose");
//! const INPUTS: &[PortSpec] = &[DETECTIONS.spec()];
//! const OUTPUTS: &[PortSpec] = &[POSE.spec()];
//! assert_eq!((INPUTS[0].name, OUTPUTS[0].name), ("detections", "robot_pose"));
//! ```
//!
//! The full guide, with a complete stage: [`crate::writing_a_stage`].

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

/// A port handle's name, for what a stage asks of its connections (`Context::has_input`).
pub trait Port {
    fn name(&self) -> &'static str;
}

impl<M> Port for Input<M> {
    fn name(&self) -> &'static str {
        self.name
    }
}

impl Port for FramesIn {
    fn name(&self) -> &'static str {
        self.name
    }
}

/// An input handle taking its sample out of a `Received` (`inputs!` uses it).
pub trait Take<'a>: Port {
    type Item;
    /// The sample's payload when it came in on this port.
    fn take(&self, sample: &crate::ports::Received<'a>) -> anyhow::Result<Option<Self::Item>>;
}

impl<'a, M: Message + 'a> Take<'a> for Input<M> {
    type Item = &'a M;
    fn take(&self, sample: &crate::ports::Received<'a>) -> anyhow::Result<Option<&'a M>> {
        sample.get(self)
    }
}

/// A camera frame borrowed from shared memory: its header and its pixels.
pub type Frame<'a> = (&'a sgloc_msgs::FrameHeader, &'a [u8]);

impl<'a> Take<'a> for FramesIn {
    type Item = Frame<'a>;
    fn take(&self, sample: &crate::ports::Received<'a>) -> anyhow::Result<Option<Frame<'a>>> {
        sample.get_frame(self)
    }
}

/// A stage's inputs as one enum, a variant per port carrying its message: `Filter::on_input`
/// matches it, so the compiler sees every input handled, and `run_filter_stage` does not
/// build for a stage whose enum and `INPUTS` name different ports. Declared with `inputs!`.
pub trait Inputs<'a>: Sized {
    /// The ports' names, a variant each.
    const PORTS: &'static [&'static str];
    /// The variant of the port the sample came in on.
    fn of(sample: &crate::ports::Received<'a>) -> anyhow::Result<Self>;
}

/// Whether `handled` names exactly the ports `declared` does (a compile-time check of a
/// stage's `Inputs` against its `INPUTS`).
pub const fn same_ports(declared: &[PortSpec], handled: &[&str]) -> bool {
    const fn eq(a: &str, b: &str) -> bool {
        let (a, b) = (a.as_bytes(), b.as_bytes());
        if a.len() != b.len() {
            return false;
        }
        let mut i = 0;
        while i < a.len() {
            if a[i] != b[i] {
                return false;
            }
            i += 1;
        }
        true
    }
    const fn has(names: &[&str], name: &str) -> bool {
        // No iterators in a const fn.
        let mut i = 0;
        while i < names.len() {
            if eq(names[i], name) {
                return true;
            }
            i += 1;
        }
        false
    }
    if declared.len() != handled.len() {
        return false;
    }
    let mut i = 0;
    while i < declared.len() {
        if !has(handled, declared[i].name) {
            return false;
        }
        i += 1;
    }
    true
}

/// Declares a stage's inputs enum (see [`Inputs`]): a variant per port, `Variant(HANDLE: type)`
/// where the type is what the handle takes (`&'a M` for an `Input<M>`, `Frame<'a>` for a
/// `FramesIn`).
///
/// ```
/// use sgloc_runtime::handles::{Input, Inputs};
/// use sgloc_msgs::{JointState, MarkerDetections};
///
/// const DETECTIONS: Input<MarkerDetections> = Input::new("detections");
/// const JOINTS: Input<JointState> = Input::new("joint_state");
///
/// sgloc_runtime::inputs! {
///     pub enum In<'a> {
///         Detections(DETECTIONS: &'a MarkerDetections),
///         Joints(JOINTS: &'a JointState),
///     }
/// }
/// assert_eq!(In::PORTS, ["detections", "joint_state"]);
/// ```
#[macro_export]
macro_rules! inputs {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident<$lt:lifetime> {
            $($(#[$vmeta:meta])* $variant:ident($port:path : $ty:ty)),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        $vis enum $name<$lt> {
            $($(#[$vmeta])* $variant($ty)),+
        }

        impl<$lt> $crate::handles::Inputs<$lt> for $name<$lt> {
            const PORTS: &'static [&'static str] = &[$($port.name),+];

            fn of(sample: &$crate::Received<$lt>) -> $crate::anyhow::Result<Self> {
                $(
                    if let Some(item) = $crate::handles::Take::take(&$port, sample)? {
                        return Ok(Self::$variant(item));
                    }
                )+
                $crate::anyhow::bail!("a sample on `{}`, which is none of the stage's inputs", sample.port)
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_msgs::{GaitEvent, JointState};

    const JOINTS: Input<JointState> = Input::new("joint_state");
    const GAIT: Input<GaitEvent> = Input::new("gait_events");

    #[test]
    fn an_inputs_enum_must_name_exactly_the_declared_ports() {
        let declared = [JOINTS.spec(), GAIT.spec().optional()];
        assert!(same_ports(&declared, &["gait_events", "joint_state"]));
        assert!(!same_ports(&declared, &["joint_state"]), "a port left out");
        assert!(
            !same_ports(&declared[..1], &["joint_state", "gait_events"]),
            "one too many"
        );
        assert!(
            !same_ports(&declared, &["joint_state", "gait_event"]),
            "a misspelt port"
        );
    }
}
