//! The process roles of the graph, one file each, and what they share: the control stream
//! (ready, start, stop), error replies to a bad message's sender, and blocking waits.

pub mod action_head;
pub mod controller;
pub mod env_worker;
pub mod journal;
pub mod perception;

use std::time::Duration;

use iceoryx2::prelude::*;

use crate::schema::{DType, Header, Invalid, Kind, Registration, RegistrationReply, Stats, View};
use crate::transport::{Client, Inbox, Ipc, Outbox, Ports, Received, view};

/// Streams every role has, besides its data streams.
pub struct Control {
    /// Launcher → processes.
    pub down: Inbox,
    /// Processes → launcher.
    pub up: Outbox,
    pub stopped: std::cell::Cell<bool>,
    last_stats: std::cell::Cell<std::time::Instant>,
    /// This process's forwards, reported with its accounting.
    pub work: std::cell::RefCell<Work>,
}

/// How long a process's forwards take, and how many rows they handled, for `coin watch`.
pub struct Work {
    rows: u64,
    window: hdrhistogram::Histogram<u64>,
}

impl Work {
    fn new() -> Work {
        Work { rows: 0, window: hdrhistogram::Histogram::new_with_bounds(1, 3_600_000_000, 2).expect("valid bounds") }
    }

    /// One forward of `rows` rows that took `took`.
    pub fn record(&mut self, rows: usize, took: Duration) {
        self.rows += rows as u64;
        let _ = self.window.record((took.as_micros() as u64).max(1));
    }

    /// Rows so far, and p50 and p99 in µs of the forwards since the last call.
    fn take(&mut self) -> (u64, u32, u32) {
        let q = |p: f64| if self.window.is_empty() { 0 } else { self.window.value_at_quantile(p).min(u32::MAX as u64) as u32 };
        let out = (self.rows, q(0.5), q(0.99));
        self.window.reset();
        out
    }
}

impl Control {
    pub fn open(ports: &Ports) -> anyhow::Result<Control> {
        let patience = Duration::from_secs(30);
        let down = ports.inbox(&ports.open("control", "down", patience)?)?;
        let up = ports.outbox(&ports.open("control", "up", patience)?, 4096)?;
        Ok(Control {
            down,
            up,
            stopped: std::cell::Cell::new(false),
            last_stats: std::cell::Cell::new(std::time::Instant::now()),
            work: std::cell::RefCell::new(Work::new()),
        })
    }

    /// Sends this process's accounting to the launcher: messages, and the forwards since the
    /// last time ([`Work`]).
    pub fn send_stats(&self, ports: &Ports) -> anyhow::Result<()> {
        let c = crate::transport::message_counts();
        let (rows, work_p50_us, work_p99_us) = self.work.borrow_mut().take();
        let stats = Stats { received: c.received, lost: c.lost, rows, work_p50_us, work_p99_us };
        let mut h = Header::new(Kind::Stats, ports.graph, ports.sender, 0);
        h.rows = 1;
        h.dtype = DType::U32 as u32;
        h.rank = 1;
        h.shape[0] = Stats::WIDTH as u32;
        self.up.send(h, |w| w.data_u32_mut().copy_from_slice(&stats.encode()))?;
        self.last_stats.set(std::time::Instant::now());
        Ok(())
    }

    /// Tells the launcher this process is `name` and ready.
    pub fn ready(&self, ports: &Ports, name: &str) -> anyhow::Result<()> {
        let h = Header::text(Kind::Ready, ports.graph, ports.sender, 0, name.len());
        self.up.send(h, |w| w.data_u8_mut().copy_from_slice(name.as_bytes()))?;
        Ok(())
    }

    /// Reads control messages; returns whether Start arrived. Sets `stopped` on Stop.
    pub fn poll(&self, graph: u64) -> anyhow::Result<bool> {
        let mut started = false;
        while let Some(s) = self.down.receive()? {
            let h = s.user_header();
            if h.graph != graph {
                continue;
            }
            match Kind::from_u32(h.kind) {
                Some(Kind::Stop) => self.stopped.set(true),
                Some(Kind::Start) => started = true,
                _ => {}
            }
        }
        Ok(started)
    }
}

/// Messages this process has refused.
static REFUSED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Counts a refused message, logs what was wrong and sends it back to its sender.
pub fn reject(errors: &Outbox, ports: &Ports, role: &str, about: &Received, why: &Invalid) -> anyhow::Result<()> {
    let h = about.user_header();
    let n = REFUSED.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
    eprintln!("[{role}] refused message {} from {:#x} on {} ({n} refused so far): {why}", h.seq, h.sender, errors.name);
    let text = why.to_string();
    let mut e = Header::text(Kind::Error, ports.graph, ports.sender, h.space, text.len());
    e.about_seq = h.seq;
    e.about_sender = h.sender;
    errors.send(e, |w| w.data_u8_mut().copy_from_slice(text.as_bytes()))?;
    Ok(())
}

/// Logs the error replies that came back for this process's own messages (others' are for
/// other senders on the same stream); returns how many.
pub fn read_errors(inbox: &Inbox, ports: &Ports, role: &str) -> anyhow::Result<u64> {
    let mut n = 0;
    while let Some(s) = inbox.receive()? {
        let Ok(v) = view(&s, ports.graph, Kind::Error, None) else { continue };
        if v.header.about_sender != ports.sender {
            continue;
        }
        let text = String::from_utf8_lossy(v.data_u8());
        eprintln!("[{role}] {} refused our message {}: {text}", inbox.name, v.header.about_seq);
        n += 1;
    }
    Ok(n)
}

/// Blocks until one of `inboxes` is notified or `timeout` passes, then empties their
/// notifications (the samples stay to be received).
pub fn wait(waitset: &WaitSet<Ipc>, inboxes: &[&Inbox], timeout: Duration) -> anyhow::Result<()> {
    waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout).map_err(|e| anyhow::anyhow!("waiting: {e:?}"))?;
    for i in inboxes {
        i.drain_events();
    }
    Ok(())
}

impl Control {
    pub fn is_stopped(&self) -> bool {
        self.stopped.get()
    }

    /// Reads the control messages waiting; whether Stop has come (then the last accounting
    /// has been sent). Sends the accounting about once a second.
    pub fn stop_requested(&self, ports: &Ports) -> anyhow::Result<bool> {
        self.poll(ports.graph)?;
        if self.is_stopped() || self.last_stats.get().elapsed() > Duration::from_secs(1) {
            self.send_stats(ports)?;
        }
        Ok(self.is_stopped())
    }
}

/// Sends a registration request to the controller and returns its answer, trying again while
/// the controller is not up yet (it may still be loading) for up to `patience`.
pub fn register(client: &Client, ports: &Ports, r: &Registration, patience: Duration) -> anyhow::Result<RegistrationReply> {
    let text = serde_json::to_string(r)?;
    let h = Header::text(Kind::Register, ports.graph, ports.sender, 0, text.len());
    let start = std::time::Instant::now();
    loop {
        match client.call(h, |w| w.data_u8_mut().copy_from_slice(text.as_bytes()), Duration::from_secs(10)) {
            Ok(reply) => {
                let v = View::new(reply.user_header(), reply.payload(), ports.graph, Kind::RegisterReply, None)?;
                return serde_json::from_slice(v.data_u8()).map_err(|e| anyhow::anyhow!("the controller's answer is not a registration reply: {e}"));
            }
            Err(e) if start.elapsed() < patience && e.to_string().contains("nothing serves") => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => return Err(e),
        }
    }
}

/// A served table: the sender serving each observation space (0 for none), and the
/// controller that published it (a new one after a restart).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Served {
    pub controller: u64,
    pub by_space: [u64; 6],
}

impl Served {
    /// The table a `served/all` message holds, if it is one.
    pub fn decode(s: &Received, graph: u64) -> Option<Served> {
        let v = view(s, graph, Kind::Served, None).ok()?;
        v.expect_data(DType::U32, &[6, 2]).ok()?;
        let d = v.data_u32();
        Some(Served { controller: v.header.sender, by_space: std::array::from_fn(|k| d[2 * k] as u64 | (d[2 * k + 1] as u64) << 32) })
    }
}

/// The newest served table on `served/all`, if one has come since the last call.
pub fn latest_served(inbox: &Inbox, graph: u64) -> anyhow::Result<Option<Served>> {
    let mut latest = None;
    while let Some(s) = inbox.receive()? {
        latest = Served::decode(&s, graph).or(latest);
    }
    Ok(latest)
}
