//! iceoryx2 ports of a stage, generic over the payload: any `sgloc_msgs::Message` as a fixed
//! value, and frames (`FrameHeader` over a `[u8]` pixel slice) as the one slice payload.
//!
//! Every pub/sub service is paired with an event service so readers can wait on a listener (a
//! subscriber cannot join a WaitSet), and with a `consumed` event service on which readers
//! acknowledge each sample, which lets a source pace itself to the slowest reader.

use anyhow::{anyhow, bail, Context as _, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::Builder as PubSubBuilder;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use sgloc_msgs::{monotonic_ns, type_name_of, FrameHeader, Message, SampleStamp, EVENT_SUFFIX};
use std::any::Any;

pub type Ipc = ipc::Service;

/// Suffix of the event service on which readers acknowledge samples.
pub const CONSUMED_SUFFIX: &str = "/consumed";

/// Largest frame (bytes) a frame publisher preallocates for when its source does not say
/// (2560x1440 grey); larger frames grow the pool.
pub const DEFAULT_MAX_FRAME_BYTES: usize = 2560 * 1440;

/// Reader slots a topic sized to its readers keeps beyond the pipeline's own (a viewer, a tap).
pub const SPARE_READERS: usize = 1;

/// Subscriber slots of `topic` carrying `M`: every port of the run must ask for the same.
pub fn max_subscribers<M: Message>(readers: usize) -> usize {
    if M::QOS.sized_to_readers {
        readers + SPARE_READERS
    } else {
        M::QOS.max_subscribers
    }
}

/// The iceoryx2 configuration of a run: its own file prefix, so two runs never see each other.
pub fn run_config(run_id: &str) -> Result<Config> {
    // iceoryx2 warns on every start that it uses its built-in defaults; that is intended here.
    set_log_level_from_env_or(LogLevel::Error);
    let mut config = Config::global_config().clone();
    let prefix = crate::shm::run_file_prefix(run_id);
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|e| anyhow!("run id `{run_id}` does not make a valid iceoryx2 prefix: {e:?}"))?;
    Ok(config)
}

pub fn create_node(stage: &str, config: &Config) -> Result<Node<Ipc>> {
    let name = NodeName::new(stage).map_err(|e| anyhow!("stage name `{stage}`: {e:?}"))?;
    NodeBuilder::new()
        .name(&name)
        .config(config)
        .create::<Ipc>()
        .map_err(|e| anyhow!("cannot create iceoryx2 node `{stage}`: {e:?}"))
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("topic `{name}` is not a valid service name: {e:?}"))
}

fn open_event(
    node: &Node<Ipc>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(16)
        .max_listeners(16)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open event service `{name}`: {e:?}"))
}

/// A pub/sub builder for `topic` with the QoS of `M` (shared by both payload shapes);
/// `readers`: the pipeline's readers of the topic.
fn pubsub_builder<P, H, M>(
    node: &Node<Ipc>,
    topic: &str,
    readers: usize,
) -> Result<PubSubBuilder<P, H, Ipc>>
where
    P: ?Sized + core::fmt::Debug + IceoryxSend,
    H: core::fmt::Debug + ZeroCopySend,
    M: Message,
{
    let q = M::QOS;
    Ok(node
        .service_builder(&service_name(topic)?)
        .publish_subscribe::<P>()
        .user_header::<H>()
        .history_size(q.history_size)
        .subscriber_max_buffer_size(q.subscriber_buffer)
        .max_publishers(q.max_publishers)
        .max_subscribers(max_subscribers::<M>(readers))
        .subscriber_max_borrowed_samples(q.subscriber_borrowed)
        .enable_safe_overflow(q.safe_overflow))
}

fn open_error<M: Message>(topic: &str, e: impl core::fmt::Debug) -> anyhow::Error {
    anyhow!(
        "cannot open topic `{topic}` ({}, {}): {e:?}",
        M::KIND,
        type_name_of::<M>()
    )
}

/// Opens (or creates) the service of `topic` carrying fixed-size messages `M`.
fn open_message_service<M: Message>(
    node: &Node<Ipc>,
    topic: &str,
) -> Result<PubSubFactory<Ipc, M, SampleStamp>> {
    pubsub_builder::<M, SampleStamp, M>(node, topic, 0)?
        .open_or_create()
        .map_err(|e| open_error::<M>(topic, e))
}

/// Opens (or creates) the service of `topic` carrying frames, for `readers` pipeline readers.
fn open_frame_service(
    node: &Node<Ipc>,
    topic: &str,
    readers: usize,
) -> Result<PubSubFactory<Ipc, [u8], FrameHeader>> {
    pubsub_builder::<[u8], FrameHeader, FrameHeader>(node, topic, readers)?
        .open_or_create()
        .map_err(|e| open_error::<FrameHeader>(topic, e))
}

/// The wake-up notifier and acknowledgement listener every output has.
struct OutputEvents {
    notifier: Notifier<Ipc>,
    consumed: Listener<Ipc>,
}

impl OutputEvents {
    fn open(node: &Node<Ipc>, topic: &str) -> Result<Self> {
        let notifier = open_event(node, &format!("{topic}{EVENT_SUFFIX}"))?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("cannot create notifier on `{topic}`: {e:?}"))?;
        let consumed = open_event(node, &format!("{topic}{CONSUMED_SUFFIX}"))?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("cannot create listener on `{topic}{CONSUMED_SUFFIX}`: {e:?}"))?;
        Ok(Self { notifier, consumed })
    }

    fn notify(&self, topic: &str) -> Result<()> {
        self.notifier
            .notify()
            .map_err(|e| anyhow!("cannot notify readers of `{topic}`: {e:?}"))?;
        Ok(())
    }
}

/// What the stage loop needs of any output, whatever it carries.
pub trait OutputPort: Any {
    fn topic(&self) -> &str;
    fn type_name(&self) -> &'static str;
    fn subscriber_count(&self) -> usize;
    fn consumed_listener(&self) -> &Listener<Ipc>;
    /// Tells readers the stream is over.
    fn send_end_of_stream(&self, sequence: u64, capture_time_ns: u64) -> Result<()>;
    /// The port as its own type (resolving a stage's outputs once, at its start).
    fn into_any(self: std::rc::Rc<Self>) -> std::rc::Rc<dyn Any>;
    /// Topics with a history: hands it to readers that connected since the last call (a late
    /// or restarted reader), and wakes them. Called by the stage loop on every wake-up.
    fn refresh(&self) {}
    /// One sample per frame, numbered by the frame (`TopicQos::resumable`).
    fn resumable(&self) -> bool;
}

/// Hands a publisher's history to readers that connected since the last look (`readers`: the
/// count then), and wakes them.
fn deliver_history<
    P: ?Sized + core::fmt::Debug + IceoryxSend,
    H: core::fmt::Debug + ZeroCopySend,
>(
    publisher: &Publisher<Ipc, P, H>,
    events: &OutputEvents,
    topic: &str,
    now: usize,
    readers: &std::cell::Cell<usize>,
) {
    if now > readers.get() {
        // iceoryx2 delivers the history to new subscribers when connections are updated.
        use iceoryx2::port::update_connections::UpdateConnections;
        if publisher.update_connections().is_ok() {
            let _ = events.notify(topic);
        }
    }
    readers.set(now);
}

/// Publisher of fixed-size messages `M`.
pub struct MessageOutput<M: Message> {
    topic: String,
    service: PubSubFactory<Ipc, M, SampleStamp>,
    publisher: Publisher<Ipc, M, SampleStamp>,
    events: OutputEvents,
    /// Readers seen at the last `refresh`.
    readers: std::cell::Cell<usize>,
}

impl<M: Message> MessageOutput<M> {
    pub fn open(node: &Node<Ipc>, topic: &str) -> Result<Self> {
        let events = OutputEvents::open(node, topic)?;
        let service = open_message_service::<M>(node, topic)?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("cannot publish on `{topic}`: {e:?}"))?;
        Ok(Self {
            topic: topic.into(),
            service,
            publisher,
            events,
            readers: std::cell::Cell::new(0),
        })
    }

    pub fn send(&self, value: &M) -> Result<()> {
        let topic = &self.topic;
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| anyhow!("cannot loan on `{topic}`: {e:?}"))?;
        sample.user_header_mut().published_ns = monotonic_ns();
        sample
            .write_payload(*value)
            .send()
            .map_err(|e| anyhow!("cannot send on `{topic}`: {e:?}"))?;
        self.events.notify(topic)
    }
}

impl<M: Message> OutputPort for MessageOutput<M> {
    fn topic(&self) -> &str {
        &self.topic
    }
    fn type_name(&self) -> &'static str {
        type_name_of::<M>()
    }
    fn subscriber_count(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }
    fn consumed_listener(&self) -> &Listener<Ipc> {
        &self.events.consumed
    }
    fn send_end_of_stream(&self, sequence: u64, capture_time_ns: u64) -> Result<()> {
        self.send(&M::end_of_stream(sequence, capture_time_ns))
    }
    fn into_any(self: std::rc::Rc<Self>) -> std::rc::Rc<dyn Any> {
        self
    }
    fn refresh(&self) {
        if M::QOS.history_size > 0 {
            deliver_history(
                &self.publisher,
                &self.events,
                &self.topic,
                self.subscriber_count(),
                &self.readers,
            );
        }
    }
    fn resumable(&self) -> bool {
        M::QOS.resumable
    }
}

/// Publisher of frames: a `FrameHeader` over pixel bytes written once into shared memory.
pub struct FrameOutput {
    topic: String,
    service: PubSubFactory<Ipc, [u8], FrameHeader>,
    publisher: Publisher<Ipc, [u8], FrameHeader>,
    events: OutputEvents,
    /// Readers seen at the last `refresh`.
    readers: std::cell::Cell<usize>,
}

impl FrameOutput {
    /// `readers`: the pipeline's readers of the topic, which size the frame pool.
    pub fn open(
        node: &Node<Ipc>,
        topic: &str,
        max_frame_bytes: usize,
        readers: usize,
    ) -> Result<Self> {
        let events = OutputEvents::open(node, topic)?;
        let service = open_frame_service(node, topic, readers)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_frame_bytes)
            // One frame is filled at a time; each loan slot is a frame of shared memory.
            .max_loaned_samples(1)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| anyhow!("cannot publish on `{topic}`: {e:?}"))?;
        Ok(Self {
            topic: topic.into(),
            service,
            publisher,
            events,
            readers: std::cell::Cell::new(0),
        })
    }

    /// Loans a frame sample of `len` bytes, lets `fill` write the pixels once, straight into
    /// shared memory, then sends it. `fill` must write every byte (OpenCV's decode or colour
    /// conversion into a `Mat` over the loan does); an error drops the loan unsent.
    pub fn send_frame(
        &self,
        header: FrameHeader,
        len: usize,
        fill: impl FnOnce(&mut [core::mem::MaybeUninit<u8>]) -> Result<()>,
    ) -> Result<()> {
        let topic = &self.topic;
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| anyhow!("cannot loan a {len}-byte frame on `{topic}`: {e:?}"))?;
        *sample.user_header_mut() = header;
        fill(sample.payload_mut())?;
        // Safety: `fill` wrote every byte (its contract).
        let mut sample = unsafe { sample.assume_init() };
        sample.user_header_mut().published_ns = monotonic_ns();
        sample
            .send()
            .map_err(|e| anyhow!("cannot send frame on `{topic}`: {e:?}"))?;
        self.events.notify(topic)
    }
}

impl OutputPort for FrameOutput {
    fn topic(&self) -> &str {
        &self.topic
    }
    fn type_name(&self) -> &'static str {
        type_name_of::<FrameHeader>()
    }
    fn subscriber_count(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }
    fn consumed_listener(&self) -> &Listener<Ipc> {
        &self.events.consumed
    }
    fn send_end_of_stream(&self, sequence: u64, capture_time_ns: u64) -> Result<()> {
        self.send_frame(
            FrameHeader::end_of_stream(sequence, capture_time_ns),
            0,
            |_| Ok(()),
        )
    }
    fn into_any(self: std::rc::Rc<Self>) -> std::rc::Rc<dyn Any> {
        self
    }
    fn refresh(&self) {
        if FrameHeader::QOS.history_size > 0 {
            deliver_history(
                &self.publisher,
                &self.events,
                &self.topic,
                self.subscriber_count(),
                &self.readers,
            );
        }
    }
    fn resumable(&self) -> bool {
        FrameHeader::QOS.resumable
    }
}

/// What a received sample holds.
enum Body<'a> {
    Message {
        value: &'a dyn Any,
        type_name: &'static str,
    },
    Frame {
        header: &'a FrameHeader,
        pixels: &'a [u8],
        in_shared_memory: bool,
    },
}

/// One received sample, borrowed from shared memory for the duration of a handler call.
pub struct Received<'a> {
    /// The input port it came in on (its name in the stage's `INPUTS`).
    pub port: &'static str,
    pub sequence: u64,
    pub capture_time_ns: u64,
    /// When the publisher sent it (`sgloc_msgs::monotonic_ns`).
    pub published_ns: u64,
    pub end_of_stream: bool,
    body: Body<'a>,
}

impl<'a> Received<'a> {
    /// The message, if this port carries `M`.
    pub fn message<M: Message>(&self) -> Result<&'a M> {
        match self.body {
            Body::Message { value, type_name } => value
                .downcast_ref::<M>()
                .ok_or_else(|| anyhow!("sample is a {type_name}, not a {}", type_name_of::<M>())),
            Body::Frame { .. } => bail!("sample is a frame, not a {}", type_name_of::<M>()),
        }
    }

    /// Pixel bytes of a frame that are not read in place from shared memory (0 for a message).
    pub fn frame_bytes_copied(&self) -> usize {
        match self.body {
            Body::Frame {
                pixels,
                in_shared_memory: false,
                ..
            } => pixels.len(),
            _ => 0,
        }
    }

    /// Pixel bytes of a frame (0 for a message).
    pub fn frame_bytes(&self) -> usize {
        match self.body {
            Body::Frame { pixels, .. } => pixels.len(),
            Body::Message { .. } => 0,
        }
    }

    /// The frame header and its pixel bytes, if this port carries frames.
    pub fn frame(&self) -> Result<(&'a FrameHeader, &'a [u8])> {
        match self.body {
            Body::Frame { header, pixels, .. } => Ok((header, pixels)),
            Body::Message { type_name, .. } => bail!("sample is a {type_name}, not a frame"),
        }
    }
}

/// Which of an input's waiting samples a stage handles: a port setting, declared with the port
/// (`PortSpec::every_sample`, `PortSpec::newest_only`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Every sample, in order: a reader that falls behind works through its queue (per-frame
    /// messages, each of which counts).
    Every,
    /// The newest only: a sample with a newer one waiting behind it is passed over, as a ROS
    /// subscriber with `queue_size = 1` (a camera's frames: a reader that falls behind takes the
    /// newest frame rather than an ever older one). End of stream is never passed over, nor the
    /// sample just before it.
    Newest,
}

/// One sample taken off an input.
pub enum Taken<'a> {
    Sample(Received<'a>),
    /// A sample that cannot be interpreted, and why.
    Bad(String),
    /// Passed over for the newer sample waiting behind it (`Delivery::Newest`).
    PassedOver {
        sequence: u64,
    },
}

/// What one `InputPort::take` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Receipt {
    /// Samples taken off the queue, passed over ones included.
    pub received: usize,
    /// It stopped at its limit with samples still waiting.
    pub more: bool,
}

/// Takes samples off a queue, in order, by `delivery`, handing each to `deliver` with
/// whether it is passed over (acknowledging it is `deliver`'s part).
///
/// `Delivery::Newest` holds the newest sample back until what follows it is known: a newer
/// sample passes it over, but an end of stream does not, so a stream's last frame is handled
/// before its end rather than lost to it (a session's last position, with a stage behind).
/// It holds two samples at most (the QoS's `subscriber_borrowed`).
fn take_in_order<S>(
    delivery: Delivery,
    limit: usize,
    mut receive: impl FnMut() -> Result<Option<S>>,
    is_end: impl Fn(&S) -> bool,
    waiting: impl Fn() -> bool,
    mut deliver: impl FnMut(S, bool),
) -> Result<Receipt> {
    let mut receipt = Receipt::default();
    if delivery == Delivery::Every {
        while let Some(sample) = receive()? {
            receipt.received += 1;
            deliver(sample, false);
            if receipt.received >= limit.max(1) {
                receipt.more = waiting();
                break;
            }
        }
        return Ok(receipt);
    }
    let mut held: Option<S> = None;
    while let Some(sample) = receive()? {
        receipt.received += 1;
        if is_end(&sample) {
            if let Some(last) = held.take() {
                deliver(last, false);
            }
            deliver(sample, false);
            receipt.more = waiting();
            return Ok(receipt);
        }
        if let Some(older) = held.replace(sample) {
            deliver(older, true);
        }
    }
    if let Some(newest) = held {
        deliver(newest, false);
    }
    Ok(receipt)
}

/// What the stage loop needs of any input.
pub trait InputPort {
    fn port(&self) -> &str;
    fn topic(&self) -> &str;
    /// One sample per frame, numbered by the frame (`TopicQos::resumable`).
    fn resumable(&self) -> bool;
    fn listener(&self) -> &Listener<Ipc>;
    /// Takes the samples waiting, in order, acknowledging each, and hands them to `handle`: at
    /// most `limit` of them (for `Delivery::Newest`, the newest waiting, and the sample before
    /// an end of stream), and every sample passed over on the way.
    fn take(
        &self,
        delivery: Delivery,
        limit: usize,
        handle: &mut dyn FnMut(Taken<'_>),
    ) -> Result<Receipt>;

    /// Calls `handle` for every sample waiting, in order, and acknowledges each. A sample that
    /// cannot be interpreted is passed as an error string.
    fn receive_each(&self, handle: &mut dyn FnMut(Result<Received<'_>, String>)) -> Result<usize> {
        let receipt = self.take(Delivery::Every, usize::MAX, &mut |taken| match taken {
            Taken::Sample(sample) => handle(Ok(sample)),
            Taken::Bad(why) => handle(Err(why)),
            Taken::PassedOver { .. } => {}
        })?;
        Ok(receipt.received)
    }
}

/// Wake-up listener and acknowledgement notifier every input has.
struct InputEvents {
    port: String,
    topic: String,
    listener: Listener<Ipc>,
    consumed: Notifier<Ipc>,
}

impl InputEvents {
    fn open(node: &Node<Ipc>, port: &str, topic: &str) -> Result<Self> {
        let listener = open_event(node, &format!("{topic}{EVENT_SUFFIX}"))?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("cannot create listener on `{topic}`: {e:?}"))?;
        let consumed = open_event(node, &format!("{topic}{CONSUMED_SUFFIX}"))?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("cannot create notifier on `{topic}{CONSUMED_SUFFIX}`: {e:?}"))?;
        Ok(Self {
            port: port.into(),
            topic: topic.into(),
            listener,
            consumed,
        })
    }

    fn acknowledge(&self) {
        // An upstream source paces itself on these; a lost ack only delays it.
        self.consumed.notify().context("acknowledge sample").ok();
    }
}

/// Subscriber of fixed-size messages `M`.
pub struct MessageInput<M: Message> {
    events: InputEvents,
    subscriber: Subscriber<Ipc, M, SampleStamp>,
}

impl<M: Message> MessageInput<M> {
    pub fn open(node: &Node<Ipc>, port: &str, topic: &str) -> Result<Self> {
        let events = InputEvents::open(node, port, topic)?;
        let subscriber = open_message_service::<M>(node, topic)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("cannot subscribe to `{topic}`: {e:?}"))?;
        Ok(Self { events, subscriber })
    }
}

impl<M: Message> InputPort for MessageInput<M> {
    fn port(&self) -> &str {
        &self.events.port
    }
    fn resumable(&self) -> bool {
        M::QOS.resumable
    }
    fn topic(&self) -> &str {
        &self.events.topic
    }
    fn listener(&self) -> &Listener<Ipc> {
        &self.events.listener
    }
    fn take(
        &self,
        delivery: Delivery,
        limit: usize,
        handle: &mut dyn FnMut(Taken<'_>),
    ) -> Result<Receipt> {
        let topic = &self.events.topic;
        take_in_order(
            delivery,
            limit,
            || {
                self.subscriber
                    .receive()
                    .map_err(|e| anyhow!("receive on `{topic}` failed: {e:?}"))
            },
            |sample| sample.payload().is_end_of_stream(),
            || self.subscriber.has_samples().unwrap_or(false),
            |sample, passed_over| {
                let value: &M = sample.payload();
                if passed_over {
                    handle(Taken::PassedOver {
                        sequence: value.sequence(),
                    });
                } else if let Err(why) = value.check() {
                    handle(Taken::Bad(format!(
                        "{} of frame {}: {why}",
                        M::KIND,
                        value.sequence()
                    )));
                } else {
                    handle(Taken::Sample(Received {
                        port: "",
                        sequence: value.sequence(),
                        capture_time_ns: value.capture_time_ns(),
                        published_ns: sample.user_header().published_ns,
                        end_of_stream: value.is_end_of_stream(),
                        body: Body::Message {
                            value,
                            type_name: type_name_of::<M>(),
                        },
                    }));
                }
                self.events.acknowledge();
            },
        )
    }
}

/// Subscriber of frames.
pub struct FrameInput {
    events: InputEvents,
    subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    shared: std::cell::RefCell<SharedMappings>,
}

impl FrameInput {
    /// `readers`: the pipeline's readers of the topic (the publisher sizes its pool by it).
    pub fn open(node: &Node<Ipc>, port: &str, topic: &str, readers: usize) -> Result<Self> {
        let events = InputEvents::open(node, port, topic)?;
        let subscriber = open_frame_service(node, topic, readers)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("cannot subscribe to `{topic}`: {e:?}"))?;
        Ok(Self {
            events,
            subscriber,
            shared: Default::default(),
        })
    }
}

/// This process's mappings of shared-memory files (`/dev/shm`), read from `/proc/self/maps`
/// when an address is not in the ones already known: proof that a frame's pixels are read in
/// place from the publisher's segment, not from a copy.
#[derive(Default)]
pub struct SharedMappings {
    ranges: Vec<(usize, usize)>,
}

impl SharedMappings {
    pub fn contains(&mut self, bytes: &[u8]) -> bool {
        let (start, end) = (
            bytes.as_ptr() as usize,
            bytes.as_ptr() as usize + bytes.len(),
        );
        let inside =
            |ranges: &[(usize, usize)]| ranges.iter().any(|&(a, b)| a <= start && end <= b);
        if inside(&self.ranges) {
            return true;
        }
        self.ranges = shared_memory_ranges();
        inside(&self.ranges)
    }
}

fn shared_memory_ranges() -> Vec<(usize, usize)> {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    maps.lines()
        .filter(|line| line.contains("/dev/shm/"))
        .filter_map(|line| {
            let (a, b) = line.split_whitespace().next()?.split_once('-')?;
            Some((
                usize::from_str_radix(a, 16).ok()?,
                usize::from_str_radix(b, 16).ok()?,
            ))
        })
        .collect()
}

impl InputPort for FrameInput {
    fn port(&self) -> &str {
        &self.events.port
    }
    fn resumable(&self) -> bool {
        FrameHeader::QOS.resumable
    }
    fn topic(&self) -> &str {
        &self.events.topic
    }
    fn listener(&self) -> &Listener<Ipc> {
        &self.events.listener
    }
    fn take(
        &self,
        delivery: Delivery,
        limit: usize,
        handle: &mut dyn FnMut(Taken<'_>),
    ) -> Result<Receipt> {
        let topic = &self.events.topic;
        take_in_order(
            delivery,
            limit,
            || {
                self.subscriber
                    .receive()
                    .map_err(|e| anyhow!("receive on `{topic}` failed: {e:?}"))
            },
            |sample| sample.user_header().is_end_of_stream(),
            || self.subscriber.has_samples().unwrap_or(false),
            |sample, passed_over| {
                let header = sample.user_header();
                let pixels: &[u8] = sample.payload();
                if passed_over {
                    handle(Taken::PassedOver {
                        sequence: header.sequence,
                    });
                } else if !header.is_end_of_stream() && pixels.len() < header.payload_len_bytes() {
                    handle(Taken::Bad(format!(
                        "frame {}: payload of {} bytes is shorter than its header's {}x{} with stride {}",
                        header.sequence,
                        pixels.len(),
                        header.width_px,
                        header.height_px,
                        header.stride_bytes
                    )));
                } else {
                    let in_shared_memory =
                        pixels.is_empty() || self.shared.borrow_mut().contains(pixels);
                    handle(Taken::Sample(Received {
                        port: "",
                        sequence: header.sequence,
                        capture_time_ns: header.capture_time_ns,
                        published_ns: header.published_ns,
                        end_of_stream: header.is_end_of_stream(),
                        body: Body::Frame {
                            header,
                            pixels,
                            in_shared_memory,
                        },
                    }));
                }
                self.events.acknowledge();
            },
        )
    }
}

/// Takes every pending notification of `listener`; returns how many there were.
///
/// iceoryx2 0.10 can leave a listener marked "notified" with its wake-up datagram already
/// consumed (a notifier that lands between the listener's state reset and its buffer drain);
/// later notifications then send no datagram and a WaitSet is not woken. Draining until a pass
/// finds nothing resets that state, and the stage loop also polls on a short tick, so a lost
/// wake-up costs at most one tick.
pub fn drain_notifications(listener: &Listener<Ipc>) -> u64 {
    let mut total = 0;
    for _ in 0..64 {
        match listener.try_wait(|_| {}) {
            Ok(0) | Err(_) => break,
            Ok(n) => total += n,
        }
    }
    total
}

/// Clears pending wake-ups of an input; the samples themselves are read with `receive_each`.
pub fn drain_wakeups(input: &dyn InputPort) {
    drain_notifications(input.listener());
}

/// Removes what dead stage processes of a run left in shared memory (the launcher calls this
/// after reaping a crashed stage and at the end of a run). Returns how many nodes were cleaned.
pub fn remove_dead_nodes(config: &Config) -> usize {
    let mut cleaned = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::<Ipc>::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

#[cfg(test)]
mod tests {
    use super::*;
    use sgloc_msgs::MarkerDetections;

    #[test]
    fn a_sample_goes_to_the_handle_of_the_port_it_came_in_on_whatever_the_order() {
        use crate::handles::{Input, Take};
        use sgloc_msgs::JointState;
        const DETECTIONS: Input<MarkerDetections> = Input::new("detections");
        const JOINTS: Input<JointState> = Input::new("joint_state");
        // A reading that says it is a JointState and comes in on `joint_state`.
        let joints = JointState {
            sequence: 7,
            ..Default::default()
        };
        let sample = Received {
            port: "joint_state",
            sequence: 7,
            capture_time_ns: 0,
            published_ns: 0,
            end_of_stream: false,
            body: Body::Message {
                value: &joints,
                type_name: type_name_of::<JointState>(),
            },
        };
        assert!(
            DETECTIONS.take(&sample).unwrap().is_none(),
            "not the detections port"
        );
        assert_eq!(JOINTS.take(&sample).unwrap().map(|j| j.sequence), Some(7));
        // A handle of the port's name but another type is an error, never a reinterpretation.
        const WRONG: Input<MarkerDetections> = Input::new("joint_state");
        assert!(WRONG.take(&sample).is_err());
    }

    /// What one `take` handed over: (sequence, passed over).
    fn take_all(
        input: &dyn InputPort,
        delivery: Delivery,
        limit: usize,
    ) -> (Vec<(u64, bool)>, Receipt) {
        let mut seen = Vec::new();
        let receipt = input
            .take(delivery, limit, &mut |taken| match taken {
                Taken::Sample(s) => seen.push((s.sequence, false)),
                Taken::PassedOver { sequence } => seen.push((sequence, true)),
                Taken::Bad(why) => panic!("bad sample: {why}"),
            })
            .unwrap();
        (seen, receipt)
    }

    /// Both deliveries over a real iceoryx2 service, in this process, under a run prefix of its own.
    #[test]
    fn newest_only_passes_over_what_waits_and_every_sample_takes_each_in_order() {
        let run_id = format!("ports-test-{}", std::process::id());
        let config = run_config(&run_id).unwrap();
        let node = create_node("ports-test", &config).unwrap();
        let output = MessageOutput::<MarkerDetections>::open(&node, "t/detections").unwrap();
        let input =
            MessageInput::<MarkerDetections>::open(&node, "detections", "t/detections").unwrap();
        let send = |sequences: std::ops::Range<u64>| {
            for sequence in sequences {
                output
                    .send(&MarkerDetections {
                        sequence,
                        ..Default::default()
                    })
                    .unwrap();
            }
        };
        send(0..5);
        let (seen, receipt) = take_all(&input, Delivery::Newest, 16);
        assert_eq!(
            seen,
            [(0, true), (1, true), (2, true), (3, true), (4, false)]
        );
        assert_eq!(
            receipt,
            Receipt {
                received: 5,
                more: false
            }
        );
        // End of stream is never passed over, even with a sample behind it.
        output.send(&MarkerDetections::end_of_stream(4, 0)).unwrap();
        send(5..6);
        let (seen, _) = take_all(&input, Delivery::Newest, 16);
        assert_eq!(seen, [(4, false)], "end of stream first");
        assert_eq!(take_all(&input, Delivery::Newest, 16).0, [(5, false)]);
        // Every sample, in order, at most `limit` a take, saying more wait.
        send(6..11);
        let (seen, receipt) = take_all(&input, Delivery::Every, 3);
        assert_eq!(seen, [(6, false), (7, false), (8, false)]);
        assert_eq!(
            receipt,
            Receipt {
                received: 3,
                more: true
            }
        );
        let (seen, receipt) = take_all(&input, Delivery::Every, 3);
        assert_eq!(seen, [(9, false), (10, false)]);
        assert_eq!(
            receipt,
            Receipt {
                received: 2,
                more: false
            }
        );
        assert_eq!(
            take_all(&input, Delivery::Newest, 3).1,
            Receipt::default(),
            "nothing twice"
        );
        // Nor is the sample an end of stream follows passed over: a stream's last frame is
        // handled, then its end (before, the last frame of a stage behind was lost).
        send(11..14);
        output
            .send(&MarkerDetections::end_of_stream(13, 0))
            .unwrap();
        let (seen, receipt) = take_all(&input, Delivery::Newest, 16);
        assert_eq!(seen, [(11, true), (12, true), (13, false), (13, false)]);
        assert_eq!(
            receipt,
            Receipt {
                received: 4,
                more: false
            }
        );
        drop((input, output, node));
        let _ = crate::shm::remove_run_files(&run_id);
    }
}
