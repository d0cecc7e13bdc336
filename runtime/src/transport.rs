//! iceoryx2 under the schema: a process's node, the services of a graph with their limits,
//! and the two port pairs every role uses, an [`Outbox`] (publisher + notifier) and an
//! [`Inbox`] (subscriber + listener). The only file that talks to iceoryx2's ports.

use std::time::Duration;

use anyhow::{Context, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::schema::{ALIGN, Header, Invalid, Kind, View, Writer, service_name};

pub type Ipc = ipc::Service;
pub type PubSub = PubSubFactory<Ipc, [u8], Header>;
pub type Event = EventFactory<Ipc>;

/// How big a graph's services must be; the launcher creates them with these limits, the
/// processes only open them.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Processes that may attach to one service (the graph's, plus a few for tools and tests).
    pub nodes: usize,
    pub publishers: usize,
    pub subscribers: usize,
    /// Messages a subscriber may hold before the publisher waits.
    pub buffer: usize,
}

impl Limits {
    pub fn for_graph(processes: usize) -> Limits {
        // Every process publishes on the control and error streams; a few spare for tools.
        Limits { nodes: processes + 4, publishers: processes + 4, subscribers: processes + 4, buffer: 64 }
    }
}

/// A stream: its publish–subscribe service and the event service beside it.
pub struct Stream {
    pub name: String,
    pub pubsub: PubSub,
    pub event: Event,
}

/// A process's handle on iceoryx2.
pub struct Ports {
    pub node: Node<Ipc>,
    pub graph_name: String,
    pub graph: u64,
    /// This process's id in headers.
    pub sender: u64,
}

fn name(s: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(s).map_err(|e| anyhow::anyhow!("'{s}' is not a valid service name: {e:?}"))
}

impl Ports {
    pub fn new(graph_name: &str, node_name: &str) -> anyhow::Result<Ports> {
        quiet_iceoryx2();
        let node_name = NodeName::new(node_name).map_err(|e| anyhow::anyhow!("node name '{node_name}': {e:?}"))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            // The process handles Ctrl-C itself (and the launcher stops it cleanly).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| anyhow::anyhow!("creating the iceoryx2 node: {e:?}"))?;
        let sender = (std::process::id() as u64) << 32 | (rand_seed() & 0xffff_ffff);
        Ok(Ports { node, graph_name: graph_name.to_string(), graph: crate::schema::graph_id(graph_name), sender })
    }

    /// Creates a stream with `limits` (the launcher's part).
    pub fn create(&self, stream: &str, space: &str, limits: Limits) -> anyhow::Result<Stream> {
        let n = service_name(&self.graph_name, stream, space);
        let svc = name(&n)?;
        let pubsub = self
            .node
            .service_builder(&svc)
            .publish_subscribe::<[u8]>()
            .user_header::<Header>()
            .payload_alignment(Alignment::new(ALIGN).expect("a power of two"))
            .max_nodes(limits.nodes)
            .max_publishers(limits.publishers)
            .max_subscribers(limits.subscribers)
            .subscriber_max_buffer_size(limits.buffer)
            .history_size(0)
            // No message is ever dropped: a full subscriber makes the publisher wait.
            .enable_safe_overflow(false)
            .create()
            .map_err(|e| anyhow::anyhow!("creating service {n}: {e:?}"))?;
        let event = self
            .node
            .service_builder(&svc)
            .event()
            .max_nodes(limits.nodes)
            .max_notifiers(limits.publishers + limits.subscribers)
            .max_listeners(limits.subscribers + limits.publishers)
            .create()
            .map_err(|e| anyhow::anyhow!("creating event service {n}: {e:?}"))?;
        Ok(Stream { name: n, pubsub, event })
    }

    /// Opens a stream the launcher created, waiting up to `patience` for it to appear.
    pub fn open(&self, stream: &str, space: &str, patience: Duration) -> anyhow::Result<Stream> {
        let n = service_name(&self.graph_name, stream, space);
        let svc = name(&n)?;
        let start = std::time::Instant::now();
        loop {
            let pubsub = self
                .node
                .service_builder(&svc)
                .publish_subscribe::<[u8]>()
                .user_header::<Header>()
                .payload_alignment(Alignment::new(ALIGN).expect("a power of two"))
                .enable_safe_overflow(false)
                .open();
            let event = self.node.service_builder(&svc).event().open();
            match (pubsub, event) {
                (Ok(pubsub), Ok(event)) => return Ok(Stream { name: n, pubsub, event }),
                (p, e) if start.elapsed() >= patience => {
                    bail!("service {n} does not exist (start the graph with `coin launch`): {:?} / {:?}", p.err(), e.err())
                }
                _ => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }

    /// A sending end on `stream`, for messages up to `max_len` bytes to begin with.
    pub fn outbox(&self, stream: &Stream, max_len: usize) -> anyhow::Result<Outbox> {
        let publisher = stream
            .pubsub
            .publisher_builder()
            .initial_max_slice_len(max_len.max(64))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow::anyhow!("a publisher on {}: {e:?}", stream.name))?;
        let notifier = stream.event.notifier_builder().create().map_err(|e| anyhow::anyhow!("a notifier on {}: {e:?}", stream.name))?;
        Ok(Outbox { publisher, notifier, seq: std::cell::Cell::new(0), name: stream.name.clone() })
    }

    /// A receiving end on `stream`.
    pub fn inbox(&self, stream: &Stream) -> anyhow::Result<Inbox> {
        let subscriber = stream.pubsub.subscriber_builder().create().map_err(|e| anyhow::anyhow!("a subscriber on {}: {e:?}", stream.name))?;
        let listener = stream.event.listener_builder().create().map_err(|e| anyhow::anyhow!("a listener on {}: {e:?}", stream.name))?;
        Ok(Inbox { subscriber, listener, name: stream.name.clone() })
    }
}

/// iceoryx2 warns on every start that it runs without a config file, which is how we run it;
/// keep its errors. `IOX2_LOG_LEVEL` still sets the level.
pub fn quiet_iceoryx2() {
    let level = match std::env::var("IOX2_LOG_LEVEL").as_deref() {
        Ok("trace") => iceoryx2_log::LogLevel::Trace,
        Ok("debug") => iceoryx2_log::LogLevel::Debug,
        Ok("info") => iceoryx2_log::LogLevel::Info,
        Ok("warn") => iceoryx2_log::LogLevel::Warn,
        _ => iceoryx2_log::LogLevel::Error,
    };
    iceoryx2_log::set_log_level(level);
}

fn rand_seed() -> u64 {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    t ^ (std::process::id() as u64).rotate_left(17)
}

/// A publisher and its notifier.
pub struct Outbox {
    publisher: Publisher<Ipc, [u8], Header>,
    notifier: Notifier<Ipc>,
    seq: std::cell::Cell<u64>,
    pub name: String,
}

impl Outbox {
    /// Sends one message: loans a sample of the size `header` needs, lets `fill` write the
    /// payload in place, sends it and wakes the receivers. Returns the message's `seq`.
    pub fn send(&self, mut header: Header, fill: impl FnOnce(&mut Writer)) -> anyhow::Result<u64> {
        self.seq.set(self.seq.get() + 1);
        header.seq = self.seq.get();
        let len = Writer::len(&header);
        let mut sample = self.publisher.loan_slice_uninit(len).map_err(|e| anyhow::anyhow!("loaning {len} bytes on {}: {e:?}", self.name))?;
        *sample.user_header_mut() = header;
        // Zeroed, so the padding between sections carries no old bytes.
        let mut sample = sample.write_from_fn(|_| 0u8);
        let mut w = Writer::new(sample.payload_mut(), header);
        fill(&mut w);
        sample.send().map_err(|e| anyhow::anyhow!("sending on {}: {e:?}", self.name))?;
        self.notifier.notify().map_err(|e| anyhow::anyhow!("notifying {}: {e:?}", self.name))?;
        Ok(self.seq.get())
    }
}

/// A received sample.
pub type Received = Sample<Ipc, [u8], Header>;

/// A subscriber and its listener.
pub struct Inbox {
    pub subscriber: Subscriber<Ipc, [u8], Header>,
    pub listener: Listener<Ipc>,
    pub name: String,
}

impl Inbox {
    /// The next message, if any.
    pub fn receive(&self) -> anyhow::Result<Option<Received>> {
        self.subscriber.receive().with_context(|| format!("receiving on {}", self.name))
    }

    /// Empties the listener's pending wake-ups (after a wait returned).
    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }
}

/// Checks a sample's header and payload against the stream's kind (and space).
pub fn view<'a>(s: &'a Received, graph: u64, kind: Kind, space: Option<u32>) -> Result<View<'a>, Invalid> {
    View::new(s.user_header(), s.payload(), graph, kind, space)
}
