//! iceoryx2 ports of a stage: every pub/sub service is paired with an event service so readers
//! can wait on a listener (a subscriber cannot join a WaitSet), and with a `consumed` event
//! service on which readers acknowledge each sample, which lets a source pace itself to the
//! slowest reader.

use anyhow::{anyhow, Context as _, Result};
use iceoryx2::prelude::*;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::service::builder::publish_subscribe::Builder as PubSubBuilder;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use sgloc_msgs::{FrameHeader, MarkerDetections, PayloadKind, TopicKind, EVENT_SUFFIX};

pub type Ipc = ipc::Service;

/// Suffix of the event service on which readers acknowledge samples.
pub const CONSUMED_SUFFIX: &str = "/consumed";

/// Largest frame (bytes) a frame publisher preallocates for; larger frames grow the pool.
pub const DEFAULT_MAX_FRAME_BYTES: usize = 1920 * 1080 * 3;

/// The iceoryx2 configuration of a run: its own file prefix, so two runs never see each other.
pub fn run_config(run_id: &str) -> Result<Config> {
    // iceoryx2 warns on every start that it uses its built-in defaults; that is intended here.
    set_log_level_from_env_or(LogLevel::Error);
    let mut config = Config::global_config().clone();
    let prefix = format!("sgloc_{run_id}_");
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

fn open_event(node: &Node<Ipc>, name: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(16)
        .max_listeners(16)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open event service `{name}`: {e:?}"))
}

/// A pub/sub builder for `topic` with its kind's QoS (shared by both payload shapes).
fn pubsub_builder<P: ?Sized + core::fmt::Debug + IceoryxSend, H: core::fmt::Debug + ZeroCopySend>(
    node: &Node<Ipc>,
    topic: &str,
    kind: &TopicKind,
) -> Result<PubSubBuilder<P, H, Ipc>> {
    let q = kind.qos;
    Ok(node
        .service_builder(&service_name(topic)?)
        .publish_subscribe::<P>()
        .user_header::<H>()
        .history_size(q.history_size)
        .subscriber_max_buffer_size(q.subscriber_buffer)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .enable_safe_overflow(q.safe_overflow))
}

fn open_frames(node: &Node<Ipc>, topic: &str, kind: &TopicKind) -> Result<PubSubFactory<Ipc, [u8], FrameHeader>> {
    pubsub_builder::<[u8], FrameHeader>(node, topic, kind)?
        .open_or_create()
        .map_err(|e| anyhow!("cannot open topic `{topic}` ({}): {e:?}", kind.name))
}

fn open_detections(node: &Node<Ipc>, topic: &str, kind: &TopicKind) -> Result<PubSubFactory<Ipc, MarkerDetections, ()>> {
    pubsub_builder::<MarkerDetections, ()>(node, topic, kind)?
        .open_or_create()
        .map_err(|e| anyhow!("cannot open topic `{topic}` ({}): {e:?}", kind.name))
}

/// Publishers of one output port; `T` is the payload kind.
pub enum Output {
    Frames {
        topic: String,
        service: PubSubFactory<Ipc, [u8], FrameHeader>,
        publisher: Publisher<Ipc, [u8], FrameHeader>,
        notifier: Notifier<Ipc>,
        consumed: Listener<Ipc>,
    },
    Detections {
        topic: String,
        service: PubSubFactory<Ipc, MarkerDetections, ()>,
        publisher: Publisher<Ipc, MarkerDetections, ()>,
        notifier: Notifier<Ipc>,
        consumed: Listener<Ipc>,
    },
}

impl Output {
    pub fn open(node: &Node<Ipc>, topic: &str, kind: &TopicKind, max_frame_bytes: usize) -> Result<Self> {
        let notifier = open_event(node, &format!("{topic}{EVENT_SUFFIX}"))?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("cannot create notifier on `{topic}`: {e:?}"))?;
        let consumed = open_event(node, &format!("{topic}{CONSUMED_SUFFIX}"))?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("cannot create listener on `{topic}{CONSUMED_SUFFIX}`: {e:?}"))?;
        Ok(match kind.payload {
            PayloadKind::Frame => {
                let service = open_frames(node, topic, kind)?;
                let publisher = service
                    .publisher_builder()
                    .initial_max_slice_len(max_frame_bytes)
                    .allocation_strategy(AllocationStrategy::PowerOfTwo)
                    .create()
                    .map_err(|e| anyhow!("cannot publish on `{topic}`: {e:?}"))?;
                Output::Frames { topic: topic.into(), service, publisher, notifier, consumed }
            }
            PayloadKind::MarkerDetections => {
                let service = open_detections(node, topic, kind)?;
                let publisher = service
                    .publisher_builder()
                    .create()
                    .map_err(|e| anyhow!("cannot publish on `{topic}`: {e:?}"))?;
                Output::Detections { topic: topic.into(), service, publisher, notifier, consumed }
            }
        })
    }

    pub fn topic(&self) -> &str {
        match self {
            Output::Frames { topic, .. } | Output::Detections { topic, .. } => topic,
        }
    }

    pub fn subscriber_count(&self) -> usize {
        match self {
            Output::Frames { service, .. } => service.dynamic_config().number_of_subscribers(),
            Output::Detections { service, .. } => service.dynamic_config().number_of_subscribers(),
        }
    }

    pub fn consumed_listener(&self) -> &Listener<Ipc> {
        match self {
            Output::Frames { consumed, .. } | Output::Detections { consumed, .. } => consumed,
        }
    }

    fn notify(&self) -> Result<()> {
        let notifier = match self {
            Output::Frames { notifier, .. } | Output::Detections { notifier, .. } => notifier,
        };
        notifier.notify().map_err(|e| anyhow!("cannot notify readers of `{}`: {e:?}", self.topic()))?;
        Ok(())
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
        let Output::Frames { publisher, topic, .. } = self else {
            return Err(anyhow!("output `{}` does not carry frames", self.topic()));
        };
        let mut sample = publisher
            .loan_slice_uninit(len)
            .map_err(|e| anyhow!("cannot loan a {len}-byte frame on `{topic}`: {e:?}"))?;
        *sample.user_header_mut() = header;
        fill(sample.payload_mut())?;
        // Safety: `fill` wrote every byte (its contract).
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| anyhow!("cannot send frame on `{topic}`: {e:?}"))?;
        self.notify()
    }

    pub fn send_detections(&self, value: &MarkerDetections) -> Result<()> {
        let Output::Detections { publisher, topic, .. } = self else {
            return Err(anyhow!("output `{}` does not carry marker detections", self.topic()));
        };
        let sample = publisher
            .loan_uninit()
            .map_err(|e| anyhow!("cannot loan on `{topic}`: {e:?}"))?;
        sample.write_payload(*value).send().map_err(|e| anyhow!("cannot send on `{topic}`: {e:?}"))?;
        self.notify()
    }

    /// Tells readers the stream is over.
    pub fn send_end_of_stream(&self, sequence: u64, capture_time_ns: u64) -> Result<()> {
        let flags = sgloc_msgs::FRAME_FLAG_END_OF_STREAM;
        match self {
            Output::Frames { .. } => self.send_frame(
                FrameHeader {
                    sequence,
                    capture_time_ns,
                    width_px: 0,
                    height_px: 0,
                    stride_bytes: 0,
                    pixel_format: 0,
                    camera_id: 0,
                    flags,
                },
                0,
                |_| Ok(()),
            ),
            Output::Detections { .. } => {
                let mut value = MarkerDetections::empty();
                value.sequence = sequence;
                value.capture_time_ns = capture_time_ns;
                value.flags = flags;
                self.send_detections(&value)
            }
        }
    }
}

/// One received sample, borrowed from shared memory for the duration of a handler call.
pub enum Received<'a> {
    Frame { header: &'a FrameHeader, pixels: &'a [u8] },
    Detections(&'a MarkerDetections),
}

impl Received<'_> {
    pub fn sequence_and_time(&self) -> (u64, u64) {
        match self {
            Received::Frame { header, .. } => (header.sequence, header.capture_time_ns),
            Received::Detections(d) => (d.sequence, d.capture_time_ns),
        }
    }

    pub fn is_end_of_stream(&self) -> bool {
        match self {
            Received::Frame { header, .. } => header.is_end_of_stream(),
            Received::Detections(d) => d.is_end_of_stream(),
        }
    }
}

pub enum InputKind {
    Frames(Subscriber<Ipc, [u8], FrameHeader>),
    Detections(Subscriber<Ipc, MarkerDetections, ()>),
}

/// Subscriber of one input port with its wake-up listener and its acknowledgement notifier.
pub struct Input {
    pub port: String,
    pub topic: String,
    pub kind: InputKind,
    pub listener: Listener<Ipc>,
    consumed: Notifier<Ipc>,
}

impl Input {
    pub fn open(node: &Node<Ipc>, port: &str, topic: &str, kind: &TopicKind) -> Result<Self> {
        let listener = open_event(node, &format!("{topic}{EVENT_SUFFIX}"))?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("cannot create listener on `{topic}`: {e:?}"))?;
        let consumed = open_event(node, &format!("{topic}{CONSUMED_SUFFIX}"))?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("cannot create notifier on `{topic}{CONSUMED_SUFFIX}`: {e:?}"))?;
        let sub_err = |e: &dyn core::fmt::Debug| anyhow!("cannot subscribe to `{topic}`: {e:?}");
        let kind = match kind.payload {
            PayloadKind::Frame => InputKind::Frames(
                open_frames(node, topic, kind)?
                    .subscriber_builder()
                    .create()
                    .map_err(|e| sub_err(&e))?,
            ),
            PayloadKind::MarkerDetections => InputKind::Detections(
                open_detections(node, topic, kind)?
                    .subscriber_builder()
                    .create()
                    .map_err(|e| sub_err(&e))?,
            ),
        };
        Ok(Self { port: port.into(), topic: topic.into(), kind, listener, consumed })
    }

    /// Clears pending wake-ups; the samples themselves are read with `receive_each`.
    pub fn drain_wakeups(&self) {
        let _ = self.listener.try_wait(|_| {});
    }

    /// Calls `handle` for every sample waiting on this input, in order, then acknowledges each.
    /// A sample that cannot be interpreted is reported to `handle` as an error string.
    pub fn receive_each(
        &self,
        mut handle: impl FnMut(Result<Received<'_>, String>),
    ) -> Result<usize> {
        let mut count = 0;
        loop {
            let got = match &self.kind {
                InputKind::Frames(sub) => match sub.receive() {
                    Ok(Some(sample)) => {
                        let header = sample.user_header();
                        let pixels: &[u8] = sample.payload();
                        if pixels.len() < header.payload_len_bytes() {
                            handle(Err(format!(
                                "frame {}: payload of {} bytes is shorter than its header's {}x{} with stride {}",
                                header.sequence, pixels.len(), header.width_px, header.height_px, header.stride_bytes
                            )));
                        } else {
                            handle(Ok(Received::Frame { header, pixels }));
                        }
                        true
                    }
                    Ok(None) => false,
                    Err(e) => return Err(anyhow!("receive on `{}` failed: {e:?}", self.topic)),
                },
                InputKind::Detections(sub) => match sub.receive() {
                    Ok(Some(sample)) => {
                        handle(Ok(Received::Detections(sample.payload())));
                        true
                    }
                    Ok(None) => false,
                    Err(e) => return Err(anyhow!("receive on `{}` failed: {e:?}", self.topic)),
                },
            };
            if !got {
                return Ok(count);
            }
            count += 1;
            // An upstream source paces itself on these; a lost ack only delays it.
            self.consumed.notify().context("acknowledge sample").ok();
        }
    }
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
