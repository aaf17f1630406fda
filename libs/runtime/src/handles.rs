//! How a stage declares its ports. Each port is a constant carrying its name and its message
//! type (`Input<M>`, `Output<M>`, `FramesIn`, `FramesOut`); the stage builds its `INPUTS` and
//! `OUTPUTS` from them (`PortSpec`), declares its inputs enum over them (`inputs!`) and its
//! outputs struct (`outputs!`), and asks for a connection with the same constant
//! (`ctx.has_input(&GAIT)`). No index constants: a sample is matched to its variant by the port
//! it came in on, and the compiler checks that the variant's type is the port's and that every
//! input has its variant. Outputs are resolved once, when the stage starts, into the struct's
//! typed fields (`Sender<M>`, `FrameSender`): sending (`ctx.send(&out.pose, &pose)`) looks
//! nothing up.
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

use crate::ports::{
    Delivery, FrameInput, FrameOutput, InputPort, Ipc, MessageInput, MessageOutput, OutputPort,
    Received,
};
use anyhow::{anyhow, bail, Result};
use iceoryx2::node::Node;
use sgloc_msgs::{type_name_of, FrameHeader, Message, MessageClock};
use std::marker::PhantomData;
use std::rc::Rc;

/// (node, port, topic, the pipeline's readers of the topic).
pub(crate) type OpenInput = fn(&Node<Ipc>, &str, &str, usize) -> Result<Box<dyn InputPort>>;
/// (node, topic, largest frame, the pipeline's readers of the topic).
pub(crate) type OpenOutput = fn(&Node<Ipc>, &str, usize, usize) -> Result<Rc<dyn OutputPort>>;

/// A port a stage declares: its name in `pipeline.toml` and what it carries. Built from a
/// handle (`POSE.spec()`), or with `PortSpec::message::<M>(name)` for any message or
/// `PortSpec::frames(name)`.
#[derive(Clone, Copy)]
pub struct PortSpec {
    pub name: &'static str,
    /// The message kind (`M::KIND`).
    pub kind: &'static str,
    /// An optional port may be left unconnected in `pipeline.toml`.
    pub optional: bool,
    /// A side input (feedback from downstream, operator commands): it may stay silent, and
    /// the stage ends without waiting for its end of stream.
    pub side: bool,
    /// A side input carrying downstream's answer to this stage's own output, frame by frame:
    /// at the end of stream the stage waits (at most `FEEDBACK_GRACE`) for the answer to the
    /// last frame, so the last frame's feedback is handled like every other's.
    pub feedback: bool,
    /// Which waiting samples the stage handles when it falls behind: the newest frame only
    /// (frames' default), or every sample in order (messages' default).
    pub delivery: Delivery,
    /// Whose clock the port's `sequence` and time are on: a capture frame's, or the robot
    /// controller's (its samples do not move the stage's frame timeline).
    pub clock: MessageClock,
    pub(crate) type_name: fn() -> &'static str,
    pub(crate) open_input: OpenInput,
    pub(crate) open_output: OpenOutput,
}

impl std::fmt::Debug for PortSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PortSpec")
            .field("name", &self.name)
            .field("type", &(self.type_name)())
            .field("optional", &self.optional)
            .field("delivery", &self.delivery)
            .finish()
    }
}

fn open_message_input<M: Message>(
    node: &Node<Ipc>,
    port: &str,
    topic: &str,
    _readers: usize,
) -> Result<Box<dyn InputPort>> {
    Ok(Box::new(MessageInput::<M>::open(node, port, topic)?))
}

fn open_message_output<M: Message>(
    node: &Node<Ipc>,
    topic: &str,
    _max_frame_bytes: usize,
    _readers: usize,
) -> Result<Rc<dyn OutputPort>> {
    Ok(Rc::new(MessageOutput::<M>::open(node, topic)?))
}

fn open_frame_input(
    node: &Node<Ipc>,
    port: &str,
    topic: &str,
    readers: usize,
) -> Result<Box<dyn InputPort>> {
    Ok(Box::new(FrameInput::open(node, port, topic, readers)?))
}

fn open_frame_output(
    node: &Node<Ipc>,
    topic: &str,
    max_frame_bytes: usize,
    readers: usize,
) -> Result<Rc<dyn OutputPort>> {
    Ok(Rc::new(FrameOutput::open(
        node,
        topic,
        max_frame_bytes,
        readers,
    )?))
}

impl PortSpec {
    /// A port carrying fixed-size messages `M`.
    pub const fn message<M: Message>(name: &'static str) -> Self {
        Self {
            name,
            kind: M::KIND,
            optional: false,
            side: false,
            feedback: false,
            delivery: Delivery::Every,
            clock: M::CLOCK,
            type_name: type_name_of::<M>,
            open_input: open_message_input::<M>,
            open_output: open_message_output::<M>,
        }
    }

    /// A port carrying frames (`FrameHeader` over pixel bytes). As an input it takes the newest
    /// frame waiting (`Delivery::Newest`): a stage slower than the camera skips to it.
    pub const fn frames(name: &'static str) -> Self {
        Self {
            name,
            kind: <FrameHeader as Message>::KIND,
            optional: false,
            side: false,
            feedback: false,
            delivery: Delivery::Newest,
            clock: MessageClock::Frame,
            type_name: type_name_of::<FrameHeader>,
            open_input: open_frame_input,
            open_output: open_frame_output,
        }
    }

    /// The same port, allowed to stay unconnected.
    pub const fn optional(self) -> Self {
        Self {
            optional: true,
            ..self
        }
    }

    /// The same port as a side input (see `side`); side inputs are optional.
    pub const fn side(self) -> Self {
        Self {
            side: true,
            optional: true,
            ..self
        }
    }

    /// The same port as a feedback input (see `feedback`): a side input the end waits for.
    pub const fn feedback(self) -> Self {
        Self {
            side: true,
            optional: true,
            feedback: true,
            ..self
        }
    }

    /// The same input, handling every sample in order however far behind it falls.
    pub const fn every_sample(self) -> Self {
        Self {
            delivery: Delivery::Every,
            ..self
        }
    }

    /// The same input, handling only the newest sample waiting (older ones are passed over and
    /// counted in the stage's `frames_skipped`).
    pub const fn newest_only(self) -> Self {
        Self {
            delivery: Delivery::Newest,
            ..self
        }
    }

    /// The versioned type name the port carries.
    pub fn type_name(&self) -> &'static str {
        (self.type_name)()
    }
}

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
    fn take(&self, sample: &Received<'a>) -> Result<Option<Self::Item>>;
}

impl<'a, M: Message + 'a> Take<'a> for Input<M> {
    type Item = &'a M;
    /// Matching is by the port's name, and the handle carries the port's type: reordering a
    /// stage's `INPUTS` cannot route a sample to the wrong handler, and a sample of another
    /// type on the port is an error, never a reinterpretation.
    fn take(&self, sample: &Received<'a>) -> Result<Option<&'a M>> {
        if sample.port != self.name {
            return Ok(None);
        }
        sample.message::<M>().map(Some)
    }
}

/// A camera frame borrowed from shared memory: its header and its pixels.
pub type Frame<'a> = (&'a sgloc_msgs::FrameHeader, &'a [u8]);

impl<'a> Take<'a> for FramesIn {
    type Item = Frame<'a>;
    fn take(&self, sample: &Received<'a>) -> Result<Option<Frame<'a>>> {
        if sample.port != self.name {
            return Ok(None);
        }
        sample.frame().map(Some)
    }
}

/// A stage's inputs as one enum, a variant per port carrying its message: `Filter::on_input`
/// matches it, so the compiler sees every input handled, and `run_filter_stage` does not
/// build for a stage whose enum and `INPUTS` name different ports. Declared with `inputs!`.
pub trait Inputs<'a>: Sized {
    /// The ports' names, a variant each.
    const PORTS: &'static [&'static str];
    /// The variant of the port the sample came in on.
    fn of(sample: &Received<'a>) -> Result<Self>;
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

/// A stage's outputs, resolved once when the stage starts: a struct whose fields are the
/// outputs' senders (`Sender<M>`, `FrameSender`, `Option<_>` for an optional port), which the
/// runtime hands to every hook. Declared with `outputs!`; `run_filter_stage` and
/// `run_source_stage` do not build for a stage whose struct and `OUTPUTS` name different ports.
pub trait Outputs: Sized {
    /// The ports' names, a field each.
    const PORTS: &'static [&'static str];
    /// Each field from the port it names (a required port that is not open is an error).
    fn resolve(opened: &OpenedOutputs<'_>) -> Result<Self>;
}

/// A stage that sends nothing (a sink).
impl Outputs for () {
    const PORTS: &'static [&'static str] = &[];
    fn resolve(_: &OpenedOutputs<'_>) -> Result<Self> {
        Ok(())
    }
}

/// The outputs the runtime opened, in `OUTPUTS`' order (`None`: an optional port the pipeline
/// leaves unconnected), for `Outputs::resolve`.
pub struct OpenedOutputs<'a> {
    pub(crate) specs: &'a [PortSpec],
    pub(crate) ports: &'a [Option<Rc<dyn OutputPort>>],
}

impl OpenedOutputs<'_> {
    /// Output `name`'s place in `OUTPUTS` and its port, if connected.
    fn find(&self, name: &str) -> Result<(usize, Option<&Rc<dyn OutputPort>>)> {
        let index = self
            .specs
            .iter()
            .position(|spec| spec.name == name)
            .ok_or_else(|| {
                anyhow!("the stage's outputs name `{name}`, which OUTPUTS does not declare")
            })?;
        Ok((index, self.ports.get(index).and_then(Option::as_ref)))
    }

    fn downcast<P: OutputPort>(
        name: &str,
        port: &Rc<dyn OutputPort>,
        carries: &str,
    ) -> Result<Rc<P>> {
        let (topic, type_name) = (port.topic().to_owned(), port.type_name());
        Rc::clone(port).into_any().downcast::<P>().map_err(|_| {
            anyhow!("output `{name}` (topic `{topic}`) carries {type_name}, not {carries}")
        })
    }
}

/// Publishes messages `M` on one output (`Context::send`).
pub struct Sender<M: Message> {
    /// The port's place in `OUTPUTS` (what the stage's measurements count it under).
    pub(crate) index: usize,
    pub(crate) port: Rc<MessageOutput<M>>,
}

/// Publishes frames on one output (`Context::send_frame`).
pub struct FrameSender {
    pub(crate) index: usize,
    pub(crate) port: Rc<FrameOutput>,
}

/// A handle resolving into a field of an outputs struct: the sender, or `Option` of it for a
/// port that may stay unconnected.
pub trait Resolve<T> {
    fn resolve(&self, opened: &OpenedOutputs<'_>) -> Result<T>;
}

fn required<T>(name: &str, sender: Option<T>) -> Result<T> {
    match sender {
        Some(sender) => Ok(sender),
        None => bail!(
            "output `{name}` is not connected (declare the field `Option<_>` for an optional port)"
        ),
    }
}

impl<M: Message> Resolve<Option<Sender<M>>> for Output<M> {
    fn resolve(&self, opened: &OpenedOutputs<'_>) -> Result<Option<Sender<M>>> {
        let (index, port) = opened.find(self.name)?;
        port.map(|port| {
            let port = OpenedOutputs::downcast(self.name, port, type_name_of::<M>())?;
            Ok(Sender { index, port })
        })
        .transpose()
    }
}

impl<M: Message> Resolve<Sender<M>> for Output<M> {
    fn resolve(&self, opened: &OpenedOutputs<'_>) -> Result<Sender<M>> {
        required(
            self.name,
            Resolve::<Option<Sender<M>>>::resolve(self, opened)?,
        )
    }
}

impl Resolve<Option<FrameSender>> for FramesOut {
    fn resolve(&self, opened: &OpenedOutputs<'_>) -> Result<Option<FrameSender>> {
        let (index, port) = opened.find(self.name)?;
        port.map(|port| {
            let port = OpenedOutputs::downcast(self.name, port, "frames")?;
            Ok(FrameSender { index, port })
        })
        .transpose()
    }
}

impl Resolve<FrameSender> for FramesOut {
    fn resolve(&self, opened: &OpenedOutputs<'_>) -> Result<FrameSender> {
        required(
            self.name,
            Resolve::<Option<FrameSender>>::resolve(self, opened)?,
        )
    }
}

/// Declares a stage's outputs struct (see [`Outputs`]): a field per port,
/// `field(HANDLE): type` where the type is the handle's sender (`Sender<M>` for an
/// `Output<M>`, `FrameSender` for a `FramesOut`), or `Option` of it for an optional port.
///
/// ```
/// use sgloc_runtime::handles::{Output, Outputs, Sender};
/// use sgloc_msgs::{GaitEvent, JointState};
///
/// const JOINTS: Output<JointState> = Output::new("joint_state");
/// const GAIT: Output<GaitEvent> = Output::new("gait_events");
///
/// sgloc_runtime::outputs! {
///     pub struct Out {
///         joints(JOINTS): Sender<JointState>,
///         gait(GAIT): Option<Sender<GaitEvent>>,
///     }
/// }
/// assert_eq!(Out::PORTS, ["joint_state", "gait_events"]);
/// ```
#[macro_export]
macro_rules! outputs {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident {
            $($(#[$fmeta:meta])* $field:ident($port:path) : $ty:ty),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        $vis struct $name {
            $($(#[$fmeta])* pub $field: $ty),+
        }

        impl $crate::handles::Outputs for $name {
            const PORTS: &'static [&'static str] = &[$($port.name),+];

            fn resolve(opened: &$crate::handles::OpenedOutputs<'_>) -> $crate::anyhow::Result<Self> {
                Ok(Self {
                    $($field: $crate::handles::Resolve::<$ty>::resolve(&$port, opened)?),+
                })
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

    const JOINTS_OUT: Output<JointState> = Output::new("joint_state");
    const GAIT_OUT: Output<GaitEvent> = Output::new("gait_events");

    crate::outputs! {
        struct RobotOut {
            joints(JOINTS_OUT): Sender<JointState>,
            gait(GAIT_OUT): Option<Sender<GaitEvent>>,
        }
    }

    #[test]
    fn outputs_resolve_once_into_typed_fields_and_refuse_what_is_not_wired() {
        let run_id = format!("handles-test-{}", std::process::id());
        let config = crate::ports::run_config(&run_id).unwrap();
        let node = crate::ports::create_node("handles-test", &config).unwrap();
        let specs = [JOINTS_OUT.spec(), GAIT_OUT.spec().optional()];
        let joints: Rc<dyn OutputPort> =
            Rc::new(MessageOutput::<JointState>::open(&node, "t/joint_state").unwrap());
        let gait: Rc<dyn OutputPort> =
            Rc::new(MessageOutput::<GaitEvent>::open(&node, "t/gait_events").unwrap());
        assert!(same_ports(&specs, RobotOut::PORTS));

        // Both wired, and the optional one left out.
        let both = [Some(Rc::clone(&joints)), Some(Rc::clone(&gait))];
        let out = RobotOut::resolve(&OpenedOutputs {
            specs: &specs,
            ports: &both,
        })
        .unwrap();
        assert_eq!((out.joints.index, out.gait.map(|g| g.index)), (0, Some(1)));
        let no_gait = [Some(Rc::clone(&joints)), None];
        let out = RobotOut::resolve(&OpenedOutputs {
            specs: &specs,
            ports: &no_gait,
        })
        .unwrap();
        assert!(out.gait.is_none());

        // A required port not wired, or wired to a topic of another type: refused, named.
        let no_joints = [None, Some(Rc::clone(&gait))];
        let e = RobotOut::resolve(&OpenedOutputs {
            specs: &specs,
            ports: &no_joints,
        })
        .err()
        .unwrap();
        assert!(
            e.to_string().contains("`joint_state` is not connected"),
            "{e}"
        );
        let crossed = [Some(Rc::clone(&gait)), Some(Rc::clone(&joints))];
        let e = RobotOut::resolve(&OpenedOutputs {
            specs: &specs,
            ports: &crossed,
        })
        .err()
        .unwrap();
        assert!(e.to_string().contains("carries sgloc/GaitEvent"), "{e}");
    }
}
