//! iceoryx2 under the schema: a process's node, the services of a graph with their limits,
//! the two port pairs every role uses, an [`Outbox`] (publisher + notifier) and an [`Inbox`]
//! (subscriber + listener), and the request–response pair of registration and gradients, a
//! [`Server`] and a [`Client`]. The only file that talks to iceoryx2's ports.

use std::time::Duration;

use anyhow::{Context, bail};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::client::Client as RawClient;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server as RawServer;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::response::Response;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as RpcFactory;

use crate::schema::{ALIGN, Header, Invalid, Kind, View, Writer, service_name};

pub type Ipc = ipc::Service;
pub type PubSub = PubSubFactory<Ipc, [u8], Header>;
pub type Event = EventFactory<Ipc>;
pub type Rpc = RpcFactory<Ipc, [u8], Header, [u8], Header>;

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

impl Stream {
    /// How many subscribers the stream has now.
    pub fn subscribers(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }
}

/// A request–response service and its two event services (requests, replies).
pub struct Service {
    pub name: String,
    pub rpc: Rpc,
    pub wake: Event,
    pub reply: Event,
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
    /// A node named `<graph>/<node_name>`, so a graph's nodes can be told from others'.
    pub fn new(graph_name: &str, node_name: &str) -> anyhow::Result<Ports> {
        quiet_iceoryx2();
        let full = format!("{graph_name}/{node_name}");
        let node_name = NodeName::new(&full).map_err(|e| anyhow::anyhow!("node name '{full}': {e:?}"))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            // The process handles Ctrl-C itself (and the launcher stops it cleanly).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| anyhow::anyhow!("creating the iceoryx2 node: {e:?}"))?;
        let sender = (std::process::id() as u64) << 32 | (rand_seed() & 0xffff_ffff);
        Ok(Ports { node, graph_name: graph_name.to_string(), graph: crate::schema::graph_id(graph_name), sender })
    }

    /// Creates a stream with `limits` (the launcher's part): no message is ever dropped, a
    /// full subscriber makes the publisher wait.
    pub fn create(&self, stream: &str, space: &str, limits: Limits) -> anyhow::Result<Stream> {
        self.create_stream(stream, space, limits, false)
    }

    /// Creates a stream of state, where only the newest message matters: a subscriber that
    /// does not read loses its oldest messages and never holds the publisher up.
    pub fn create_state(&self, stream: &str, space: &str, limits: Limits) -> anyhow::Result<Stream> {
        self.create_stream(stream, space, Limits { buffer: 4, ..limits }, true)
    }

    fn create_stream(&self, stream: &str, space: &str, limits: Limits, overflow: bool) -> anyhow::Result<Stream> {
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
            .enable_safe_overflow(overflow)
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

    /// Creates a request–response service with `limits` (the launcher's part).
    pub fn create_service(&self, service: &str, space: &str, limits: Limits) -> anyhow::Result<Service> {
        let n = service_name(&self.graph_name, service, space);
        let rpc = self
            .node
            .service_builder(&name(&n)?)
            .request_response::<[u8], [u8]>()
            .request_user_header::<Header>()
            .response_user_header::<Header>()
            .request_payload_alignment(Alignment::new(ALIGN).expect("a power of two"))
            .response_payload_alignment(Alignment::new(ALIGN).expect("a power of two"))
            .max_nodes(limits.nodes)
            .max_clients(limits.publishers)
            .max_servers(2)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            .enable_safe_overflow_for_requests(false)
            .enable_safe_overflow_for_responses(false)
            .create()
            .map_err(|e| anyhow::anyhow!("creating service {n}: {e:?}"))?;
        let event = |suffix: &str| -> anyhow::Result<Event> {
            let en = format!("{n}{suffix}");
            self.node
                .service_builder(&name(&en)?)
                .event()
                .max_nodes(limits.nodes)
                .max_notifiers(limits.publishers + 2)
                .max_listeners(limits.publishers + 2)
                .create()
                .map_err(|e| anyhow::anyhow!("creating event service {en}: {e:?}"))
        };
        Ok(Service { name: n.clone(), rpc, wake: event("")?, reply: event("/reply")? })
    }

    /// Opens a request–response service the launcher created, waiting up to `patience`.
    pub fn open_service(&self, service: &str, space: &str, patience: Duration) -> anyhow::Result<Service> {
        let n = service_name(&self.graph_name, service, space);
        let reply_name = format!("{n}/reply");
        let start = std::time::Instant::now();
        loop {
            let rpc = self
                .node
                .service_builder(&name(&n)?)
                .request_response::<[u8], [u8]>()
                .request_user_header::<Header>()
                .response_user_header::<Header>()
                .request_payload_alignment(Alignment::new(ALIGN).expect("a power of two"))
                .response_payload_alignment(Alignment::new(ALIGN).expect("a power of two"))
                .enable_safe_overflow_for_requests(false)
                .enable_safe_overflow_for_responses(false)
                .open();
            let wake = self.node.service_builder(&name(&n)?).event().open();
            let reply = self.node.service_builder(&name(&reply_name)?).event().open();
            match (rpc, wake, reply) {
                (Ok(rpc), Ok(wake), Ok(reply)) => return Ok(Service { name: n, rpc, wake, reply }),
                (r, _, _) if start.elapsed() >= patience => {
                    bail!("service {n} does not exist (is graph '{}' running? start it with `coin launch`): {:?}", self.graph_name, r.err())
                }
                _ => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }

    /// The answering end of `service`.
    pub fn server(&self, service: &Service) -> anyhow::Result<Server> {
        let server = service
            .rpc
            .server_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow::anyhow!("a server on {}: {e:?}", service.name))?;
        let listener = service.wake.listener_builder().create().map_err(|e| anyhow::anyhow!("a listener on {}: {e:?}", service.name))?;
        let notifier = service.reply.notifier_builder().create().map_err(|e| anyhow::anyhow!("a notifier on {}: {e:?}", service.name))?;
        Ok(Server { server, listener, notifier, name: service.name.clone() })
    }

    /// The asking end of `service`.
    pub fn client(&self, service: &Service) -> anyhow::Result<Client> {
        let client = service
            .rpc
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(|e| anyhow::anyhow!("a client on {}: {e:?}", service.name))?;
        let notifier = service.wake.notifier_builder().create().map_err(|e| anyhow::anyhow!("a notifier on {}: {e:?}", service.name))?;
        let listener = service.reply.listener_builder().create().map_err(|e| anyhow::anyhow!("a listener on {}: {e:?}", service.name))?;
        Ok(Client { client, notifier, listener, seq: std::cell::Cell::new(0), name: service.name.clone() })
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

    /// A reading end on the stream of state `stream/space` if it exists now: a subscriber
    /// alone, which the owner polls. It has no listener, so no sender ever wakes it, and a
    /// stream of state drops what it does not read: it can hold nobody up (`coin watch`).
    pub fn state_reader(&self, stream: &str, space: &str) -> anyhow::Result<StateReader> {
        let n = service_name(&self.graph_name, stream, space);
        let pubsub = self
            .node
            .service_builder(&name(&n)?)
            .publish_subscribe::<[u8]>()
            .user_header::<Header>()
            .payload_alignment(Alignment::new(ALIGN).expect("a power of two"))
            .open()
            .map_err(|e| anyhow::anyhow!("opening {n}: {e:?}"))?;
        if !pubsub.static_config().has_safe_overflow() {
            bail!("{n} is not a stream of state; reading it could hold its senders up");
        }
        let subscriber = pubsub.subscriber_builder().create().map_err(|e| anyhow::anyhow!("a subscriber on {n}: {e:?}"))?;
        Ok(StateReader { subscriber, name: n })
    }

    /// A receiving end on `stream`.
    pub fn inbox(&self, stream: &Stream) -> anyhow::Result<Inbox> {
        let subscriber = stream.pubsub.subscriber_builder().create().map_err(|e| anyhow::anyhow!("a subscriber on {}: {e:?}", stream.name))?;
        let listener = stream.event.listener_builder().create().map_err(|e| anyhow::anyhow!("a listener on {}: {e:?}", stream.name))?;
        // A stream of state drops old messages by design; only the others are accounted.
        let accounted = !stream.pubsub.static_config().has_safe_overflow();
        Ok(Inbox { subscriber, listener, name: stream.name.clone(), accounted, last_seq: Default::default() })
    }
}

/// The iceoryx2 nodes alive on this machine: (id, name).
pub fn alive_nodes() -> Vec<(String, String)> {
    use iceoryx2::node::NodeView;
    let mut alive = Vec::new();
    let _ = Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::<Ipc>::Alive(v) = state {
            let name = v.details().as_ref().map(|d| d.name().as_str().to_string()).unwrap_or_default();
            alive.push((v.id().to_string(), name));
        }
        CallbackProgression::Continue
    });
    alive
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

impl Outbox {
    /// Sends a message another host's process sent, as it is: its header (sender and `seq`
    /// included, so the receiver's accounting sees the original sender) and payload. For the
    /// bridge; the receiver validates it as any other.
    pub fn forward(&self, header: &Header, payload: &[u8]) -> anyhow::Result<()> {
        let mut sample =
            self.publisher.loan_slice_uninit(payload.len()).map_err(|e| anyhow::anyhow!("loaning {} bytes on {}: {e:?}", payload.len(), self.name))?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(payload);
        sample.send().map_err(|e| anyhow::anyhow!("sending on {}: {e:?}", self.name))?;
        self.notifier.notify().map_err(|e| anyhow::anyhow!("notifying {}: {e:?}", self.name))?;
        Ok(())
    }

    /// The publisher's id, which its messages carry as their origin.
    pub fn publisher_id(&self) -> iceoryx2::identifiers::UniquePublisherId {
        self.publisher.id()
    }
}

/// See [`Ports::state_reader`].
pub struct StateReader {
    subscriber: Subscriber<Ipc, [u8], Header>,
    pub name: String,
}

impl StateReader {
    /// The next message waiting, if any.
    pub fn receive(&self) -> anyhow::Result<Option<Received>> {
        self.subscriber.receive().with_context(|| format!("receiving on {}", self.name))
    }
}

/// A received sample.
pub type Received = Sample<Ipc, [u8], Header>;

/// A subscriber and its listener.
pub struct Inbox {
    pub subscriber: Subscriber<Ipc, [u8], Header>,
    pub listener: Listener<Ipc>,
    pub name: String,
    /// Whether this stream's messages count in [`message_counts`] (not a stream of state).
    accounted: bool,
    /// The last `seq` seen from each sender, to find gaps.
    last_seq: std::cell::RefCell<std::collections::HashMap<u64, u64>>,
}

/// Messages this process received on its accounted streams, and those it never got: a gap in
/// a sender's `seq` numbers (every [`Outbox`] numbers its messages 1, 2, 3, ...).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MessageCounts {
    pub received: u64,
    pub lost: u64,
}

static RECEIVED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
static LOST: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// This process's [`MessageCounts`] so far.
pub fn message_counts() -> MessageCounts {
    use std::sync::atomic::Ordering::Relaxed;
    MessageCounts { received: RECEIVED.load(Relaxed), lost: LOST.load(Relaxed) }
}

impl Inbox {
    /// The next message, if any.
    pub fn receive(&self) -> anyhow::Result<Option<Received>> {
        let s = self.subscriber.receive().with_context(|| format!("receiving on {}", self.name))?;
        if let Some(s) = &s
            && self.accounted
        {
            self.account(s.user_header());
        }
        Ok(s)
    }

    /// Counts a message and any gap before it in its sender's numbering. A sender's first
    /// message sets its start: what it sent before this inbox existed was never meant for it.
    fn account(&self, h: &Header) {
        use std::sync::atomic::Ordering::Relaxed;
        RECEIVED.fetch_add(1, Relaxed);
        let mut last = self.last_seq.borrow_mut();
        let prev = last.insert(h.sender, h.seq);
        if let Some(prev) = prev
            && h.seq > prev + 1
        {
            LOST.fetch_add(h.seq - prev - 1, Relaxed);
        }
    }

    /// Empties the listener's pending wake-ups (after a wait returned).
    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }
}

/// A request received, to be answered through its [`Server`].
pub type Request = ActiveRequest<Ipc, [u8], Header, [u8], Header>;
/// A response received.
pub type Reply = Response<Ipc, [u8], Header>;

/// Writes a message with `header` into `buf` (zeroed first, so padding carries no old bytes).
fn write_message(buf: &mut [std::mem::MaybeUninit<u8>], header: Header, fill: impl FnOnce(&mut Writer)) -> &mut [u8] {
    for b in buf.iter_mut() {
        b.write(0);
    }
    // SAFETY: every byte was just written.
    let buf = unsafe { &mut *(buf as *mut [std::mem::MaybeUninit<u8>] as *mut [u8]) };
    fill(&mut Writer::new(buf, header));
    buf
}

/// A request–response server and the listener that wakes it.
pub struct Server {
    server: RawServer<Ipc, [u8], Header, [u8], Header>,
    pub listener: Listener<Ipc>,
    notifier: Notifier<Ipc>,
    pub name: String,
}

impl Server {
    /// The next request, if any.
    pub fn receive(&self) -> anyhow::Result<Option<Request>> {
        self.server.receive().map_err(|e| anyhow::anyhow!("receiving on {}: {e:?}", self.name))
    }

    pub fn has_requests(&self) -> bool {
        self.server.has_requests().unwrap_or(false)
    }

    /// Answers `request` with one message: `fill` writes the payload in place.
    pub fn respond(&self, request: &Request, mut header: Header, fill: impl FnOnce(&mut Writer)) -> anyhow::Result<()> {
        header.about_seq = request.user_header().seq;
        header.about_sender = request.user_header().sender;
        let len = Writer::len(&header);
        let mut r = request.loan_slice_uninit(len).map_err(|e| anyhow::anyhow!("loaning {len} bytes on {}: {e:?}", self.name))?;
        *r.user_header_mut() = header;
        write_message(r.payload_mut(), header, fill);
        // SAFETY: `write_message` initialised every byte.
        let r = unsafe { r.assume_init() };
        r.send().map_err(|e| anyhow::anyhow!("answering on {}: {e:?}", self.name))?;
        self.notifier.notify().map_err(|e| anyhow::anyhow!("notifying {}: {e:?}", self.name))?;
        Ok(())
    }

    /// Answers `request` with a message another host's server sent, as it is (the bridge).
    pub fn respond_forwarded(&self, request: &Request, header: &Header, payload: &[u8]) -> anyhow::Result<()> {
        let mut r = request.loan_slice_uninit(payload.len()).map_err(|e| anyhow::anyhow!("loaning {} bytes on {}: {e:?}", payload.len(), self.name))?;
        *r.user_header_mut() = *header;
        let r = r.write_from_slice(payload);
        r.send().map_err(|e| anyhow::anyhow!("answering on {}: {e:?}", self.name))?;
        self.notifier.notify().map_err(|e| anyhow::anyhow!("notifying {}: {e:?}", self.name))?;
        Ok(())
    }

    /// Answers `request` with an error saying `why`.
    pub fn refuse(&self, request: &Request, graph: u64, sender: u64, why: &str) -> anyhow::Result<()> {
        let h = Header::text(Kind::Error, graph, sender, request.user_header().space, why.len());
        self.respond(request, h, |w| w.data_u8_mut().copy_from_slice(why.as_bytes()))
    }

    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }
}

/// A request–response client, the notifier that wakes its server and the listener for replies.
pub struct Client {
    client: RawClient<Ipc, [u8], Header, [u8], Header>,
    notifier: Notifier<Ipc>,
    listener: Listener<Ipc>,
    seq: std::cell::Cell<u64>,
    pub name: String,
}

impl Client {
    /// Sends one request and waits up to `timeout` for its answer. An error response becomes
    /// an error naming the service and the server's reason.
    pub fn call(&self, mut header: Header, fill: impl FnOnce(&mut Writer), timeout: Duration) -> anyhow::Result<Reply> {
        self.seq.set(self.seq.get() + 1);
        header.seq = self.seq.get();
        let len = Writer::len(&header);
        let mut r = self.client.loan_slice_uninit(len).map_err(|e| anyhow::anyhow!("loaning {len} bytes on {}: {e:?}", self.name))?;
        *r.user_header_mut() = header;
        write_message(r.payload_mut(), header, fill);
        // SAFETY: `write_message` initialised every byte.
        let r = unsafe { r.assume_init() };
        let pending = r.send().map_err(|e| anyhow::anyhow!("sending a request on {}: {e:?}", self.name))?;
        self.answer(pending, timeout, true)
    }

    /// Sends a request another host's client sent, as it is (the bridge), and waits up to
    /// `timeout` for the answer, which comes back as it is too (an error answer included).
    pub fn call_forwarded(&self, header: &Header, payload: &[u8], timeout: Duration) -> anyhow::Result<Reply> {
        let mut r = self.client.loan_slice_uninit(payload.len()).map_err(|e| anyhow::anyhow!("loaning {} bytes on {}: {e:?}", payload.len(), self.name))?;
        *r.user_header_mut() = *header;
        let r = r.write_from_slice(payload);
        let pending = r.send().map_err(|e| anyhow::anyhow!("sending a request on {}: {e:?}", self.name))?;
        self.answer(pending, timeout, false)
    }

    fn answer(
        &self,
        pending: iceoryx2::pending_response::PendingResponse<Ipc, [u8], Header, [u8], Header>,
        timeout: Duration,
        errors_fail: bool,
    ) -> anyhow::Result<Reply> {
        self.notifier.notify().map_err(|e| anyhow::anyhow!("notifying {}: {e:?}", self.name))?;
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some(reply) = pending.receive().map_err(|e| anyhow::anyhow!("receiving on {}: {e:?}", self.name))? {
                let h = reply.user_header();
                if errors_fail && h.kind == Kind::Error as u32 {
                    let why = View::new(h, reply.payload(), h.graph, Kind::Error, None)
                        .map(|v| String::from_utf8_lossy(v.data_u8()).into_owned())
                        .unwrap_or_else(|e| format!("an unreadable error ({e})"));
                    bail!("{} refused the request: {why}", self.name);
                }
                return Ok(reply);
            }
            let now = std::time::Instant::now();
            if now >= deadline {
                bail!("no answer on {} within {timeout:?} (is its server alive?)", self.name);
            }
            if pending.number_of_server_connections() == 0 {
                bail!("nothing serves {} (is its process running?)", self.name);
            }
            let _ = self.listener.timed_wait(|_| {}, (deadline - now).min(Duration::from_millis(50)));
        }
    }
}

/// Checks a sample's header and payload against the stream's kind (and space).
pub fn view<'a>(s: &'a Received, graph: u64, kind: Kind, space: Option<u32>) -> Result<View<'a>, Invalid> {
    View::new(s.user_header(), s.payload(), graph, kind, space)
}
