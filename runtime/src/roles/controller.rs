//! The controller process: the registry of perception modules, the batched forward of every
//! environment whose embeddings have arrived (whatever their spaces), and the gradient service
//! of its frozen weights.
//!
//! - **Registration** (`register/controller`): a perception module asks to be plugged in for
//!   its space; the controller checks its output shape and from then on takes that space's
//!   embeddings from it alone (a newer module replaces an older one at once: every row is
//!   produced whole by one module, so every step is served wholly by one). `Remove` unplugs.
//!   A module whose iceoryx2 node dies is unplugged too. Which sender serves each space is
//!   published on `served/all`, where the env worker and the modules read it.
//! - **Inference**: one forward per loop for every embedding row waiting, published per action
//!   space on `actemb/<space>`.
//! - **Gradients** (`grad/controller`): between inference batches, forward and vector–Jacobian
//!   products for a trainer of a new module.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use coin_env::{ActionSpace, ObservationSpace};
use coin_modules::checkpoint::RunDir;
use coin_modules::controller::{Controller, Prompts};
use coin_modules::perception::Observation;
use coin_modules::train::RunManifest;
use iceoryx2::prelude::*;

use super::{Control, read_errors, reject, wait};
use crate::schema::{DType, Header, Invalid, Kind, Registration, RegistrationReply, Row, View};
use crate::status::{ControllerStatus, EVENTS_KEPT, PlugEvent, PlugWhat, StatusOut, unix_ms};
use crate::transport::{Inbox, Ipc, Outbox, Ports, Request, Server, view};

pub struct ControllerConfig {
    pub graph: String,
    pub run: std::path::PathBuf,
    pub action_spaces: Vec<ActionSpace>,
    pub device: Device,
    /// Most environments in one forward.
    pub max_batch: usize,
}

/// The module serving a space.
#[derive(Debug, Clone)]
struct Plugged {
    sender: u64,
    /// The pointer's slots its rows carry.
    slots: usize,
    node: String,
    checkpoint: String,
    /// When it registered: a module on another host is seen alive there a little later.
    since: Instant,
}

/// What the controller knows and checks every message against.
struct Model {
    controller: Controller,
    l: usize,
    d: usize,
    q: usize,
    vocab: u32,
    action_spaces: Vec<ActionSpace>,
    device: Device,
}

impl Model {
    /// Checks an embedding-shaped message of `slots` slots a row: `[L + slots, d]` f32 rows
    /// with the slots' mask and `extra` more f32 in aux, and token prompts that fit.
    fn check(&self, v: &View, slots: usize, extra: usize) -> Result<(), Invalid> {
        let pointer = self.controller.pointer.is_some();
        if pointer != (slots > 0) {
            return Err(Invalid::Shape(match pointer {
                true => "this controller has a pointer and reads each row's slots after its embeddings; the message has none".into(),
                false => format!("{slots} slots a row for a controller without a pointer"),
            }));
        }
        v.expect_data(DType::F32, &[(self.l + slots) as u32, self.d as u32])?;
        if v.header.aux_len as usize != slots + extra {
            return Err(Invalid::Shape(format!("aux of {} f32 per row, expected {slots} slots' mask and {extra} more", v.header.aux_len)));
        }
        if v.header.prompt_dtype != DType::U32 as u32 {
            return Err(Invalid::Shape("embedding prompts are token ids".into()));
        }
        for (r, row) in v.rows().iter().enumerate() {
            if row.action_space as usize >= ActionSpace::ALL.len() || !self.action_spaces.contains(&ActionSpace::ALL[row.action_space as usize]) {
                return Err(Invalid::Row { row: r, what: format!("action space {} has no head in this graph", row.action_space) });
            }
            let p = v.prompt_tokens(r);
            if p.len() as u32 > v.header.prompt_width || p.iter().any(|&t| t >= self.vocab) {
                return Err(Invalid::Row { row: r, what: "a prompt token outside the vocabulary".into() });
            }
            if self.l + p.len() + self.q > self.controller.cfg.n_positions {
                return Err(Invalid::Row { row: r, what: format!("a prompt of {} tokens is too long", p.len()) });
            }
            let mask = &v.aux_f32()[r * (slots + extra)..r * (slots + extra) + slots];
            if let Some(m) = mask.iter().find(|&&m| m != 0.0 && m != 1.0) {
                return Err(Invalid::Row { row: r, what: format!("a slot mask of {m}, not 0 or 1") });
            }
        }
        v.expect_finite()
    }

    /// The slots a checked message's rows carry.
    fn slots_of(&self, v: &View) -> usize {
        (v.header.shape[0] as usize).saturating_sub(self.l)
    }

    /// What a checked message's rows send, and their prompts.
    fn inputs(&self, v: &View) -> candle_core::Result<(Observation, Vec<Vec<u32>>)> {
        let n = v.rows().len();
        let (slots, aux) = (self.slots_of(v), v.header.aux_len as usize);
        let prompts: Vec<Vec<u32>> = (0..n).map(|r| v.prompt_tokens(r).to_vec()).collect();
        let joined = Tensor::from_slice(v.data_f32(), (n, self.l + slots, self.d), &self.device)?;
        let mask = (slots > 0)
            .then(|| {
                let m: Vec<f32> = (0..n).flat_map(|r| v.aux_f32()[r * aux..r * aux + slots].iter().copied()).collect();
                Tensor::from_vec(m, (n, slots), &self.device)
            })
            .transpose()?;
        let o = Observation::split(&joined, self.l, mask).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok((o, prompts))
    }
}

pub fn run(cfg: ControllerConfig) -> anyhow::Result<()> {
    let role = "controller";
    let ports = Ports::new(&cfg.graph, "controller")?;
    let run = RunDir(cfg.run.clone());
    let manifest = RunManifest::read(&run)?;
    let modules = manifest.modules(&run)?;
    let m = &manifest.config.model;
    let (controller, store) = coin_modules::model::load_controller(&modules.module("controller", None), &cfg.device, true, m, 0)?;
    let vocab = controller.cfg.vocab_size as u32;
    let model = Model {
        controller,
        l: m.obs_tokens,
        d: manifest.config.d(),
        q: m.action_tokens,
        vocab,
        action_spaces: cfg.action_spaces.clone(),
        device: cfg.device.clone(),
    };
    let weights_sha256 = store.digest();
    let run_path = std::fs::canonicalize(&cfg.run).unwrap_or(cfg.run.clone()).display().to_string();

    let patience = Duration::from_secs(30);
    let control = Control::open(&ports)?;
    // Every space's stream exists from the launch on, so a module can plug in at any time.
    let mut inputs: Vec<(ObservationSpace, Inbox, Outbox)> = Vec::new();
    for &s in ObservationSpace::ALL {
        let inbox = ports.inbox(&ports.open("emb", s.name(), patience)?)?;
        let errors = ports.outbox(&ports.open("error", &format!("emb-{}", s.name()), patience)?, 4096)?;
        inputs.push((s, inbox, errors));
    }
    let mut outputs: BTreeMap<ActionSpace, (Outbox, Inbox)> = BTreeMap::new();
    for &a in &cfg.action_spaces {
        let out = ports.outbox(&ports.open("actemb", a.name(), patience)?, cfg.max_batch * (model.q * model.d * 4 + 64))?;
        let errors = ports.inbox(&ports.open("error", &format!("actemb-{}", a.name()), patience)?)?;
        outputs.insert(a, (out, errors));
    }
    let register = ports.server(&ports.open_service("register", "controller", patience)?)?;
    let grad = ports.server(&ports.open_service("grad", "controller", patience)?)?;
    let served_out = ports.outbox(&ports.open("served", "all", patience)?, 4096)?;
    let status_out = StatusOut::open(&ports, "controller")?;
    let mut log = PlugLog::default();
    let mut last_status = Instant::now() - Duration::from_secs(1);
    let remote_nodes = ports.inbox(&ports.open("nodes", "remote", patience)?)?;
    let mut remote = RemoteNodes::default();
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| anyhow::anyhow!("a wait set: {e:?}"))?;
    let mut guards = Vec::new();
    for (_, inbox, _) in &inputs {
        guards.push(waitset.attach_notification(&inbox.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?);
    }
    for listener in [&control.down.listener, &register.listener, &grad.listener] {
        guards.push(waitset.attach_notification(listener).map_err(|e| anyhow::anyhow!("{e:?}"))?);
    }
    control.ready(&ports, role)?;

    let mut plugged: [Option<Plugged>; 6] = Default::default();
    // Senders replaced or removed: their late messages are dropped without a word.
    let mut retired: BTreeSet<u64> = BTreeSet::new();
    // Modules unplugged because their node was not seen alive: one on another host was only
    // out of reach (a link down past the lease), and is plugged in again when it is seen.
    let mut lost: [Option<Plugged>; 6] = Default::default();
    let mut last_served = Instant::now() - Duration::from_secs(1);
    let mut last_liveness = Instant::now();
    let mut changed = true;
    loop {
        while let Some(req) = register.receive()? {
            let reply = registration(&req, &ports, &model, &mut plugged, &mut retired, &weights_sha256, &run_path, &mut log);
            changed |= log.changed;
            let text = serde_json::to_string(&reply)?;
            let h = Header::text(Kind::RegisterReply, ports.graph, ports.sender, 0, text.len());
            // A client gone before its answer costs only the answer.
            if let Err(e) = register.respond(&req, h, |w| w.data_u8_mut().copy_from_slice(text.as_bytes())) {
                eprintln!("[{role}] could not answer a registration: {e:#}");
            }
        }
        if last_liveness.elapsed() > Duration::from_millis(250) {
            last_liveness = Instant::now();
            remote.read(&remote_nodes, ports.graph)?;
            let mut alive: BTreeSet<String> = crate::transport::alive_nodes().into_iter().map(|(id, _)| id).collect();
            alive.extend(remote.alive());
            for (k, p) in plugged.iter_mut().enumerate() {
                if p.is_some() {
                    // Another module took the space since.
                    lost[k] = None;
                }
                if let Some(m) = p
                    && m.since.elapsed() > REMOTE_GRACE
                    && !alive.contains(&m.node)
                {
                    eprintln!("[{role}] the {} module ({:#x}) died or is out of reach; its space is unplugged", ObservationSpace::ALL[k], m.sender);
                    log.add(ObservationSpace::ALL[k], PlugWhat::Lost, m);
                    retired.insert(m.sender);
                    lost[k] = p.take();
                    changed = true;
                }
                if p.is_none()
                    && let Some(m) = lost[k].take_if(|m| alive.contains(&m.node))
                {
                    eprintln!("[{role}] the {} module ({:#x}) is back; its space is served again", ObservationSpace::ALL[k], m.sender);
                    log.add(ObservationSpace::ALL[k], PlugWhat::Back, &m);
                    retired.remove(&m.sender);
                    *p = Some(Plugged { since: Instant::now(), ..m });
                    changed = true;
                }
            }
        }
        if changed || last_served.elapsed() > Duration::from_millis(200) {
            publish_served(&served_out, &ports, &plugged)?;
            last_served = Instant::now();
            changed = false;
        }
        if std::mem::take(&mut log.changed) || last_status.elapsed() > Duration::from_secs(1) {
            status_out.send(&ControllerStatus { unix_ms: unix_ms(), events: log.events.iter().cloned().collect() })?;
            last_status = Instant::now();
        }

        // Every embedding that has arrived from a plugged module, up to a batch.
        let mut rows: Vec<Row> = Vec::new();
        let mut prompts: Vec<Vec<u32>> = Vec::new();
        let mut obs: Vec<Observation> = Vec::new();
        for (space, inbox, errors) in &inputs {
            while rows.len() < cfg.max_batch {
                let Some(s) = inbox.receive()? else { break };
                let sender = s.user_header().sender;
                if retired.contains(&sender) {
                    continue;
                }
                let checked = view(&s, ports.graph, Kind::Embedding, Some(space.index() as u32)).and_then(|v| {
                    let slots = match &plugged[space.index()] {
                        Some(p) if p.sender == sender => p.slots,
                        _ => return Err(Invalid::Shape(format!("sender {sender:#x} is not the registered {space} module; register first"))),
                    };
                    model.check(&v, slots, 0).map(|_| v)
                });
                match checked {
                    Ok(v) => {
                        let (o, p) = model.inputs(&v)?;
                        rows.extend_from_slice(v.rows());
                        prompts.extend(p);
                        obs.push(o);
                    }
                    Err(why) => reject(errors, &ports, role, &s, &why)?,
                }
            }
        }
        if !rows.is_empty() {
            let b = rows.len();
            let started = Instant::now();
            let (q, d) = (model.q, model.d);
            let (emb, _) = model.controller.forward_observed(&Observation::cat(&obs)?, &Prompts::new(&prompts))?;
            let emb = emb.flatten_all()?.to_vec1::<f32>()?;
            for (&space, (out, _)) in &outputs {
                let mine: Vec<usize> = (0..b).filter(|&r| rows[r].action_space as usize == space.index()).collect();
                if mine.is_empty() {
                    continue;
                }
                let mut h = Header::new(Kind::ActionEmbedding, ports.graph, ports.sender, space.index() as u32);
                h.rows = mine.len() as u32;
                h.dtype = DType::F32 as u32;
                h.rank = 2;
                h.shape[..2].copy_from_slice(&[q as u32, d as u32]);
                out.send(h, |w| {
                    for (k, &r) in mine.iter().enumerate() {
                        w.rows_mut()[k] = Row { prompt_len: 0, data_len: (q * d) as u16, ..rows[r] };
                        w.data_f32_mut()[k * q * d..(k + 1) * q * d].copy_from_slice(&emb[r * q * d..(r + 1) * q * d]);
                    }
                })?;
            }
            control.work.borrow_mut().record(b, started.elapsed());
        }
        // One gradient request per inference batch, so the environments keep their pace.
        if let Some(req) = grad.receive()?
            && let Err(e) = serve_gradient(&grad, &req, &ports, &model)
        {
            eprintln!("[{role}] could not answer a gradient request (its client gone?): {e:#}");
        }
        for (_, errors) in outputs.values() {
            read_errors(errors, &ports, role)?;
        }
        if control.stop_requested(&ports)? {
            return Ok(());
        }
        let busy = inputs.iter().any(|(_, i, _)| i.subscriber.has_samples().unwrap_or(false)) || grad.has_requests() || register.has_requests();
        if !busy {
            let all: Vec<&Inbox> = inputs.iter().map(|(_, i, _)| i).chain([&control.down]).collect();
            wait(&waitset, &all, Duration::from_millis(100))?;
            register.drain_events();
            grad.drain_events();
        }
    }
}

/// How long after its registration a module may not yet be seen alive: one on another host
/// is announced by the bridges within a few hundred milliseconds.
const REMOTE_GRACE: Duration = Duration::from_secs(1);

/// The nodes of the graph alive on other hosts, as this host's bridge last said (none
/// without a bridge, and none once it has been silent for a second: it is gone, and with it
/// the way to them).
#[derive(Default)]
struct RemoteNodes {
    ids: BTreeSet<String>,
    at: Option<Instant>,
}

impl RemoteNodes {
    fn read(&mut self, inbox: &Inbox, graph: u64) -> anyhow::Result<()> {
        while let Some(s) = inbox.receive()? {
            let Ok(v) = view(&s, graph, Kind::RemoteNodes, None) else { continue };
            self.ids = String::from_utf8_lossy(v.data_u8()).lines().map(str::to_string).collect();
            self.at = Some(Instant::now());
        }
        Ok(())
    }

    fn alive(&self) -> impl Iterator<Item = String> + '_ {
        let fresh = self.at.is_some_and(|t| t.elapsed() < Duration::from_secs(1));
        self.ids.iter().filter(move |_| fresh).cloned()
    }
}

/// The controller's hot-plug events, for `status/controller`; `changed` says a new one came.
#[derive(Default)]
struct PlugLog {
    seq: u64,
    events: std::collections::VecDeque<PlugEvent>,
    changed: bool,
}

impl PlugLog {
    fn add(&mut self, space: ObservationSpace, what: PlugWhat, m: &Plugged) {
        self.seq += 1;
        if self.events.len() == EVENTS_KEPT {
            self.events.pop_front();
        }
        let checkpoint = m.checkpoint.chars().take(12).collect();
        self.events.push_back(PlugEvent { seq: self.seq, unix_ms: unix_ms(), space: space.name().to_string(), what, sender: m.sender, checkpoint });
        self.changed = true;
    }
}

fn publish_served(out: &Outbox, ports: &Ports, plugged: &[Option<Plugged>; 6]) -> anyhow::Result<()> {
    let mut h = Header::new(Kind::Served, ports.graph, ports.sender, 0);
    h.rows = 1;
    h.dtype = DType::U32 as u32;
    h.rank = 2;
    h.shape[..2].copy_from_slice(&[6, 2]);
    out.send(h, |w| {
        for (k, p) in plugged.iter().enumerate() {
            let s = p.as_ref().map_or(0, |p| p.sender);
            w.data_u32_mut()[2 * k..2 * k + 2].copy_from_slice(&[s as u32, (s >> 32) as u32]);
        }
    })?;
    Ok(())
}

/// Decides a registration request; never fails (a bad request is answered, not fatal).
#[allow(clippy::too_many_arguments)]
fn registration(
    req: &Request,
    ports: &Ports,
    model: &Model,
    plugged: &mut [Option<Plugged>; 6],
    retired: &mut BTreeSet<u64>,
    weights_sha256: &str,
    run: &str,
    log: &mut PlugLog,
) -> RegistrationReply {
    let mut reply = RegistrationReply {
        accepted: false,
        message: String::new(),
        previous: None,
        run: run.to_string(),
        obs_tokens: model.l,
        d: model.d,
        weights_sha256: weights_sha256.to_string(),
        served: vec![],
        action_spaces: model.action_spaces.iter().map(|a| a.name().to_string()).collect(),
    };
    let decided = (|| -> Result<String, String> {
        let v = View::new(req.user_header(), req.payload(), ports.graph, Kind::Register, None).map_err(|e| e.to_string())?;
        let r: Registration = serde_json::from_slice(v.data_u8()).map_err(|e| format!("a malformed registration: {e}"))?;
        let space_of = |s: &str| s.parse::<ObservationSpace>().map_err(|e| e.to_string());
        match r {
            Registration::Describe => Ok("described".into()),
            Registration::Remove { space } => {
                let s = space_of(&space)?;
                let old = plugged[s.index()].take().ok_or(format!("no module serves {s}"))?;
                retired.insert(old.sender);
                reply.previous = Some(old.sender);
                log.add(s, PlugWhat::Removed, &old);
                eprintln!("[controller] unplugged the {s} module ({:#x})", old.sender);
                Ok(format!("unplugged the {s} module"))
            }
            Registration::Plug { space, obs_tokens, d, slots, sender, node, checkpoint_sha256 } => {
                let s = space_of(&space)?;
                if (obs_tokens, d) != (model.l, model.d) {
                    return Err(format!("a module giving [{obs_tokens}, {d}] per row; this controller reads [{}, {}]", model.l, model.d));
                }
                match (model.controller.pointer.is_some(), slots > 0) {
                    (true, false) => return Err("a module sending no slots; this controller has a pointer (model.pointer) and reads them".into()),
                    (false, true) => return Err(format!("a module sending {slots} slots a row; this controller has no pointer to read them")),
                    _ => {}
                }
                if sender == 0 || retired.contains(&sender) {
                    return Err(format!("sender id {sender:#x} is not usable"));
                }
                let new = Plugged { sender, slots, node, checkpoint: checkpoint_sha256.clone(), since: Instant::now() };
                let old = plugged[s.index()].replace(new.clone());
                let what = if old.as_ref().is_some_and(|o| o.sender != sender) { PlugWhat::Replaced } else { PlugWhat::Plugged };
                log.add(s, what, &new);
                match old {
                    Some(o) if o.sender != sender => {
                        retired.insert(o.sender);
                        reply.previous = Some(o.sender);
                        eprintln!(
                            "[controller] the {s} module {sender:#x} (checkpoint {}) replaces {:#x} ({})",
                            short(&checkpoint_sha256),
                            o.sender,
                            short(&o.checkpoint)
                        );
                        Ok(format!("replaced the {s} module"))
                    }
                    _ => {
                        eprintln!("[controller] plugged the {s} module {sender:#x} (checkpoint {})", short(&checkpoint_sha256));
                        Ok(format!("plugged the {s} module"))
                    }
                }
            }
        }
    })();
    match decided {
        Ok(m) => {
            reply.accepted = true;
            reply.message = m;
        }
        Err(m) => reply.message = m,
    }
    reply.served = plugged.iter().map(|p| p.as_ref().map_or(0, |p| p.sender)).collect();
    reply
}

fn short(sha: &str) -> &str {
    &sha[..sha.len().min(12)]
}

/// A gradient service's answer: its kind, rows, f32 data of `per` a row, and f32 aux.
struct Answer {
    kind: Kind,
    rows: Vec<Row>,
    data: Vec<f32>,
    per: usize,
    aux: Vec<f32>,
}

/// Answers a forward, vector–Jacobian or token-table request on the frozen weights, or
/// refuses it. With a pointer, a forward answers its logits over the slots in aux, and a
/// vector–Jacobian product takes their upstream gradient in aux after the heads'.
fn serve_gradient(server: &Server, req: &Request, ports: &Ports, model: &Model) -> anyhow::Result<()> {
    let kind = Kind::from_u32(req.user_header().kind);
    let (q, d) = (model.q, model.d);
    let answer = (|| -> anyhow::Result<Answer> {
        let want = match kind {
            Some(Kind::TokenTable) => {
                View::new(req.user_header(), req.payload(), ports.graph, Kind::TokenTable, None)?;
                let table = model.controller.token_embeddings();
                let rows = vec![Row::default(); table.dim(0)?];
                return Ok(Answer { kind: Kind::TokenTableReply, rows, data: table.flatten_all()?.to_vec1()?, per: d, aux: vec![] });
            }
            Some(k @ (Kind::GradForward | Kind::GradVjp)) => k,
            _ => return Err(Invalid::Shape(format!("message kind {} on the controller's gradient service", req.user_header().kind)).into()),
        };
        let v = View::new(req.user_header(), req.payload(), ports.graph, want, None)?;
        let slots = model.slots_of(&v);
        let upstream_len = if want == Kind::GradVjp { q * d + slots } else { 0 };
        if want == Kind::GradVjp && v.header.aux_len as usize != slots + upstream_len {
            return Err(Invalid::Shape(format!(
                "an upstream gradient of {} f32 per row, expected the slots' mask [{slots}], then [{q}, {d}] and the pointer's [{slots}]",
                v.header.aux_len
            ))
            .into());
        }
        model.check(&v, slots, upstream_len)?;
        let (obs, prompts) = model.inputs(&v)?;
        let prompts = Prompts::new(&prompts);
        let (n, rows) = (v.rows().len(), v.rows().to_vec());
        if want == Kind::GradForward {
            let (emb, logits) = model.controller.forward_observed(&obs, &prompts)?;
            let aux = logits.map_or(Ok(vec![]), |l| l.flatten_all()?.to_vec1())?;
            return Ok(Answer { kind: Kind::GradForwardReply, rows, data: emb.flatten_all()?.to_vec1()?, per: q * d, aux });
        }
        // aux: the slots' mask, the heads' upstream [q, d], the pointer's upstream [slots].
        let aux = slots + q * d + slots;
        let part = |from: usize, len: usize| -> Vec<f32> { (0..n).flat_map(|r| v.aux_f32()[r * aux + from..r * aux + from + len].iter().copied()).collect() };
        let upstream = Tensor::from_vec(part(slots, q * d), (n, q, d), &model.device)?;
        let pointer_upstream = (slots > 0).then(|| Tensor::from_vec(part(slots + q * d, slots), (n, slots), &model.device)).transpose()?;
        let g = coin_modules::gradients::controller_vjp(&model.controller, &obs, &prompts, &upstream, pointer_upstream.as_ref())?;
        Ok(Answer { kind: Kind::GradVjpReply, rows, data: g.flatten_all()?.to_vec1()?, per: (model.l + slots) * d, aux: vec![] })
    })();
    match answer {
        Ok(a) => {
            let mut h = Header::new(a.kind, ports.graph, ports.sender, 0);
            h.rows = a.rows.len() as u32;
            h.dtype = DType::F32 as u32;
            h.rank = 2;
            h.aux_len = (a.aux.len() / a.rows.len().max(1)) as u32;
            match a.kind {
                Kind::TokenTableReply => {
                    h.rank = 1;
                    h.shape[0] = d as u32;
                }
                _ => h.shape[..2].copy_from_slice(&[(a.per / d) as u32, d as u32]),
            }
            server.respond(req, h, |w| {
                for (k, r) in a.rows.iter().enumerate() {
                    w.rows_mut()[k] = Row { prompt_len: 0, data_len: a.per as u16, ..*r };
                }
                w.data_f32_mut().copy_from_slice(&a.data);
                w.aux_f32_mut().copy_from_slice(&a.aux);
            })
        }
        Err(e) => {
            eprintln!("[controller] refused a gradient request: {e:#}");
            server.refuse(req, ports.graph, ports.sender, &format!("{e:#}"))
        }
    }
}
