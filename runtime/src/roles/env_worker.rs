//! The env worker: hosts many environment instances of any combinations, publishes each
//! environment's observation on its observation space's stream, and steps it when its action
//! comes back. Episodes run on evaluation seeds, the same as `coin eval`'s.
//!
//! It plays only the spaces the controller says are served (`served/all`): episodes of a space
//! without a module wait for one (and after `unserved_timeout` end as unserved); when a
//! space's module goes away its running episodes are interrupted and played again later; when
//! a module replaces another, the space's pending observations are sent again. Delivery is at
//! least once, so an action for a step already taken is a duplicate and ignored.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use coin_env::observation::{GRID_LEN, INVENTORY_LEN, INVENTORY_ROWS, LIST_LEN, LIST_ROWS, Observer, symbol, text, write_grid, write_inventory, write_list};
use coin_env::render::View as Camera;
use coin_env::{ActionSpace, Combination, Env, ObservationSpace, Split, Status};
use iceoryx2::prelude::*;

use super::journal::{Journal, Resumed};
use super::{Control, read_errors, reject, wait};
use crate::schema::{DType, Header, Invalid, Kind, Progress, Row};
use crate::transport::{Inbox, Ipc, Outbox, Ports, view};

/// Most environments in one observation message.
pub const MAX_ROWS: usize = 256;

pub struct EnvConfig {
    pub graph: String,
    pub combos: Vec<Combination>,
    pub episodes: usize,
    /// Environments played at once.
    pub envs: usize,
    pub image_size: usize,
    /// Re-send an observation whose action has not come back after this long.
    pub resend_after: Duration,
    /// Episodes of a space no module serves end as unserved after waiting this long.
    pub unserved_timeout: Duration,
    /// Where episodes are journaled; a restarted worker plays only what the journal lacks.
    pub journal: Option<std::path::PathBuf>,
    /// The first environment id: a restarted worker starts above its predecessors' ids, so a
    /// late action for one of theirs is never taken for one of its own.
    pub first_env_id: u32,
}

/// How one episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeResult {
    pub env: u32,
    pub combo: u32,
    pub episode: u32,
    pub success: bool,
    /// No module served its observation space in time: it was never played to its end.
    pub unserved: bool,
    pub steps: u32,
    /// `coin_modules::eval::digest` of the actions taken.
    pub actions: u64,
}

/// u32 per episode in a Done message.
pub const DONE_WIDTH: usize = 7;

impl EpisodeResult {
    pub fn encode(&self) -> [u32; DONE_WIDTH] {
        let status = if self.unserved { 2 } else { self.success as u32 };
        [self.env, self.combo, self.episode, status, self.steps, self.actions as u32, (self.actions >> 32) as u32]
    }

    pub fn decode(e: &[u32]) -> EpisodeResult {
        EpisodeResult {
            env: e[0],
            combo: e[1],
            episode: e[2],
            success: e[3] == 1,
            unserved: e[3] == 2,
            steps: e[4],
            actions: e[5] as u64 | (e[6] as u64) << 32,
        }
    }
}

/// Data elements per row of an observation message, and aux f32 per row.
pub fn obs_shape(space: ObservationSpace, image_size: usize, text_len: usize) -> (DType, Vec<u32>, usize) {
    let inv = INVENTORY_LEN + INVENTORY_ROWS;
    match space {
        ObservationSpace::Text | ObservationSpace::Symbol => (DType::U8, vec![text_len as u32], 0),
        ObservationSpace::List => (DType::F32, vec![LIST_ROWS as u32, (LIST_LEN / LIST_ROWS) as u32], LIST_ROWS + inv),
        ObservationSpace::Grid => (DType::F32, vec![13, 7, 7], inv),
        ObservationSpace::TopView | ObservationSpace::SideView => (DType::U8, vec![3, image_size as u32, image_size as u32], inv),
    }
}

struct Live {
    env: Env,
    actions: Vec<u8>,
    combo: u32,
    episode: u32,
    sent: Instant,
}

struct Worker<'a> {
    ports: &'a Ports,
    observer: Observer,
    obs_out: BTreeMap<ObservationSpace, Outbox>,
    live: HashMap<u32, Live>,
}

impl Worker<'_> {
    /// `status/env`: per combination its episodes so far, and one running episode per
    /// observation space, the same one until it ends (`followed`).
    fn status(&self, followed: &mut [Option<u32>; 6], combos: usize, results: &[EpisodeResult]) -> crate::status::EnvStatus {
        let mut counts = vec![[0u32; 2]; combos];
        for r in results.iter().filter(|r| !r.unserved) {
            let c = &mut counts[r.combo as usize];
            c[0] += 1;
            c[1] += r.success as u32;
        }
        let mut live = Vec::new();
        for (k, f) in followed.iter_mut().enumerate() {
            if f.is_none_or(|id| !self.live.contains_key(&id)) {
                *f = self.live.iter().filter(|(_, l)| l.env.combo().obs.index() == k).map(|(&id, _)| id).min();
            }
            if let Some(id) = *f {
                let l = &self.live[&id];
                live.push(crate::status::LiveEpisode {
                    env: id,
                    combo: l.combo,
                    episode: l.episode,
                    step: l.env.steps() as u32,
                    key: l.env.state().key(),
                    action: l.actions.last().copied(),
                });
            }
        }
        crate::status::EnvStatus { unix_ms: crate::status::unix_ms(), combos: counts, live }
    }

    /// Publishes the observations of `envs`, one message per observation space and up to
    /// [`MAX_ROWS`] environments.
    fn publish(&mut self, envs: &[u32]) -> anyhow::Result<()> {
        let mut by_space: BTreeMap<ObservationSpace, Vec<u32>> = BTreeMap::new();
        for &e in envs {
            by_space.entry(self.live[&e].env.combo().obs).or_default().push(e);
        }
        for (space, ids) in by_space {
            for chunk in ids.chunks(MAX_ROWS) {
                self.publish_space(space, chunk)?;
            }
        }
        Ok(())
    }

    fn publish_space(&mut self, space: ObservationSpace, ids: &[u32]) -> anyhow::Result<()> {
        let texts: Vec<String> = match space {
            ObservationSpace::Text => ids.iter().map(|e| text(self.live[e].env.state())).collect(),
            ObservationSpace::Symbol => ids.iter().map(|e| symbol(self.live[e].env.state())).collect(),
            _ => Vec::new(),
        };
        let prompts: Vec<String> = ids.iter().map(|e| self.live[e].env.instruction().text()).collect();
        let text_len = texts.iter().map(|t| t.len()).max().unwrap_or(0);
        let (dtype, shape, aux) = obs_shape(space, self.observer.renderer().size(), text_len);
        let mut h = Header::new(Kind::Observation, self.ports.graph, self.ports.sender, space.index() as u32);
        h.rows = ids.len() as u32;
        h.prompt_width = prompts.iter().map(|p| p.len()).max().unwrap_or(0) as u32;
        h.prompt_dtype = DType::U8 as u32;
        h.dtype = dtype as u32;
        h.rank = shape.len() as u32;
        h.shape[..shape.len()].copy_from_slice(&shape);
        h.aux_len = aux as u32;
        let per = h.row_elems();
        let live = &self.live;
        let renderer = self.observer.renderer();
        let out = &self.obs_out[&space];
        out.send(h, |w| {
            for (r, &e) in ids.iter().enumerate() {
                let l = &live[&e];
                w.rows_mut()[r] = Row {
                    env: e,
                    step: l.env.steps() as u32,
                    obs_space: space.index() as u16,
                    action_space: l.env.combo().action.index() as u16,
                    prompt_len: prompts[r].len() as u16,
                    data_len: texts.get(r).map_or(per, |t| t.len()) as u16,
                };
            }
            let pw = h.prompt_width as usize;
            for (r, p) in prompts.iter().enumerate() {
                w.prompt_u8_mut()[r * pw..r * pw + p.len()].copy_from_slice(p.as_bytes());
            }
            for (r, &e) in ids.iter().enumerate() {
                let s = live[&e].env.state();
                match space {
                    ObservationSpace::Text | ObservationSpace::Symbol => {
                        w.data_u8_mut()[r * per..r * per + texts[r].len()].copy_from_slice(texts[r].as_bytes());
                    }
                    ObservationSpace::List => {
                        let mut mask = [0f32; LIST_ROWS];
                        write_list(s, &mut w.data_f32_mut()[r * per..(r + 1) * per], &mut mask);
                        let aux_row = &mut w.aux_f32_mut()[r * aux..(r + 1) * aux];
                        let (m, inv) = aux_row.split_at_mut(LIST_ROWS);
                        m.copy_from_slice(&mask);
                        let (inv_rows, inv_mask) = inv.split_at_mut(INVENTORY_LEN);
                        write_inventory(s, inv_rows, inv_mask);
                    }
                    ObservationSpace::Grid => {
                        write_grid(s, &mut w.data_f32_mut()[r * GRID_LEN..(r + 1) * GRID_LEN]);
                        let aux_row = &mut w.aux_f32_mut()[r * aux..(r + 1) * aux];
                        let (inv_rows, inv_mask) = aux_row.split_at_mut(INVENTORY_LEN);
                        write_inventory(s, inv_rows, inv_mask);
                    }
                    ObservationSpace::TopView | ObservationSpace::SideView => {
                        let cam = if space == ObservationSpace::TopView { Camera::Top } else { Camera::Side };
                        renderer.render(cam, s, &mut w.data_u8_mut()[r * per..(r + 1) * per]);
                        let aux_row = &mut w.aux_f32_mut()[r * aux..(r + 1) * aux];
                        let (inv_rows, inv_mask) = aux_row.split_at_mut(INVENTORY_LEN);
                        write_inventory(s, inv_rows, inv_mask);
                    }
                }
            }
        })?;
        let now = Instant::now();
        for e in ids {
            if let Some(l) = self.live.get_mut(e) {
                l.sent = now;
            }
        }
        Ok(())
    }
}

/// Runs the env worker until every episode is played and the launcher says stop.
pub fn run(cfg: EnvConfig) -> anyhow::Result<()> {
    let ports = Ports::new(&cfg.graph, "env")?;
    let role = "env";
    let patience = Duration::from_secs(30);
    let control = Control::open(&ports)?;
    let obs_spaces: Vec<ObservationSpace> = {
        let mut v: Vec<_> = cfg.combos.iter().map(|c| c.obs).collect();
        v.sort();
        v.dedup();
        v
    };
    let act_spaces: Vec<ActionSpace> = {
        let mut v: Vec<_> = cfg.combos.iter().map(|c| c.action).collect();
        v.sort();
        v.dedup();
        v
    };
    let max_obs = MAX_ROWS * (3 * cfg.image_size * cfg.image_size + 4096);
    let mut obs_out = BTreeMap::new();
    let mut obs_errors = Vec::new();
    for &s in &obs_spaces {
        obs_out.insert(s, ports.outbox(&ports.open("obs", s.name(), patience)?, max_obs)?);
        obs_errors.push(ports.inbox(&ports.open("error", &format!("obs-{}", s.name()), patience)?)?);
    }
    let mut actions: Vec<(ActionSpace, Inbox, Outbox)> = Vec::new();
    for &a in &act_spaces {
        let inbox = ports.inbox(&ports.open("action", a.name(), patience)?)?;
        let errors = ports.outbox(&ports.open("error", &format!("action-{}", a.name()), patience)?, 4096)?;
        actions.push((a, inbox, errors));
    }
    let served_in = ports.inbox(&ports.open("served", "all", patience)?)?;
    let progress_out = ports.outbox(&ports.open("progress", "all", patience)?, 4096)?;
    let status_out = crate::status::StatusOut::open(&ports, "env")?;
    let mut followed: [Option<u32>; 6] = [None; 6];
    let observer = Observer::new(cfg.image_size).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut w = Worker { ports: &ports, observer, obs_out, live: HashMap::new() };

    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| anyhow::anyhow!("a wait set: {e:?}"))?;
    let mut guards = Vec::new();
    for (_, inbox, _) in &actions {
        guards.push(waitset.attach_notification(&inbox.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?);
    }
    for i in [&control.down, &served_in] {
        guards.push(waitset.attach_notification(&i.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?);
    }
    let mut inboxes: Vec<&Inbox> = actions.iter().map(|(_, i, _)| i).collect();
    inboxes.extend([&control.down, &served_in]);

    control.ready(&ports, role)?;
    // Wait for the launcher's go.
    loop {
        if control.poll(ports.graph)? {
            break;
        }
        if control.is_stopped() {
            return Ok(());
        }
        wait(&waitset, &inboxes, Duration::from_millis(100))?;
    }
    let (mut journal, resumed) = match &cfg.journal {
        Some(p) => {
            let (j, r) = Journal::open(p)?;
            (Some(j), r)
        }
        None => (None, Resumed::default()),
    };
    let done: HashSet<(u32, u32)> = resumed.finished.iter().map(|e| (e.combo, e.episode)).collect();
    // Episode-major, so every combination is under way from the start.
    let combos = cfg.combos.len() as u32;
    let mut queue: VecDeque<(u32, u32)> = (0..cfg.episodes as u32).flat_map(|i| (0..combos).map(move |c| (c, i))).filter(|e| !done.contains(e)).collect();
    let total = queue.len() + done.len();
    // Episodes in the queue per observation space, so the per-loop checks need not walk it.
    let mut queued = [0u32; 6];
    for &(c, _) in &queue {
        queued[cfg.combos[c as usize].obs.index()] += 1;
    }
    let mut next_id = cfg.first_env_id;
    let mut results: Vec<EpisodeResult> = resumed.finished;
    results.reserve(total);
    let mut n = Counts { interrupted: resumed.interrupted.len() as u32, ..Counts::default() };
    if !done.is_empty() || !resumed.interrupted.is_empty() {
        eprintln!(
            "[{role}] resuming from the journal: {} episodes finished, {} interrupted by the crash are played again",
            done.len(),
            resumed.interrupted.len()
        );
    }
    let mut latency = Latency::new();
    let mut journaled = results.len();
    let mut served = [0u64; 6];
    let mut unserved_since = [Instant::now(); 6];
    let mut last_progress = Instant::now();
    let mut done_sent = false;
    loop {
        let mut to_publish = Vec::new();
        if let Some(now) = super::latest_served(&served_in, ports.graph)?.map(|s| s.by_space) {
            for (k, &space) in ObservationSpace::ALL.iter().enumerate() {
                let (was, is) = (served[k], now[k]);
                if was == is {
                    continue;
                }
                let mine: Vec<u32> = w.live.iter().filter(|(_, l)| l.env.combo().obs == space).map(|(id, _)| *id).collect();
                if is == 0 {
                    // Its module went away: its episodes stop here and are played again later.
                    for id in &mine {
                        let l = w.live.remove(id).expect("listed");
                        queue.push_front((l.combo, l.episode));
                    }
                    queued[k] += mine.len() as u32;
                    n.interrupted += mine.len() as u32;
                    unserved_since[k] = Instant::now();
                    if !mine.is_empty() {
                        eprintln!("[{role}] {space} is no longer served: {} running episodes interrupted, to be played again", mine.len());
                    }
                } else if was != 0 {
                    // A new module: what the old one had not answered goes to the new one.
                    to_publish.extend(mine);
                }
            }
            served = now;
        }
        let is_served = |c: u32| served[cfg.combos[c as usize].obs.index()] != 0;
        let mut ready = Vec::new();
        for (space, inbox, errors) in &actions {
            while let Some(s) = inbox.receive()? {
                let checked = view(&s, ports.graph, Kind::Action, Some(space.index() as u32)).and_then(|v| {
                    v.expect_data(DType::U32, &[1])?;
                    let mut fresh = Vec::new();
                    for (r, row) in v.rows().iter().enumerate() {
                        if v.data_u32()[r] as usize >= space.num_actions() {
                            return Err(Invalid::Row { row: r, what: format!("action {} is not in {space}", v.data_u32()[r]) });
                        }
                        let Some(l) = w.live.get(&row.env) else {
                            // An environment that has ended (ids are never reused) or was interrupted.
                            if row.env < next_id {
                                n.duplicates += 1;
                                continue;
                            }
                            return Err(Invalid::UnknownEnv(row.env));
                        };
                        match (row.step as usize).cmp(&l.env.steps()) {
                            std::cmp::Ordering::Less => n.duplicates += 1,
                            std::cmp::Ordering::Equal => fresh.push((row.env, row.step, v.data_u32()[r] as u8)),
                            std::cmp::Ordering::Greater => {
                                return Err(Invalid::StepOrder { env: row.env, found: row.step, expected: l.env.steps() as u32 });
                            }
                        }
                    }
                    Ok(fresh)
                });
                match checked {
                    Ok(rows) => ready.extend(rows),
                    Err(why) => {
                        n.rejected += 1;
                        reject(errors, &ports, role, &s, &why)?;
                    }
                }
            }
        }
        let mut finished = Vec::new();
        for (id, step, a) in ready {
            let Some(l) = w.live.get_mut(&id) else { continue };
            if step as usize != l.env.steps() {
                // Two copies of one action came in this very round.
                n.duplicates += 1;
                continue;
            }
            n.steps += 1;
            n.steps_by_space[l.env.combo().obs.index()] += 1;
            latency.record(l.sent.elapsed());
            let status = l.env.step(a).map_err(|e| anyhow::anyhow!("environment {id}: {e}"))?;
            l.actions.push(a);
            if status == Status::Running {
                to_publish.push(id);
            } else {
                finished.push((id, status));
            }
        }
        for (id, status) in finished {
            let l = w.live.remove(&id).expect("present");
            to_publish.retain(|&e| e != id);
            results.push(EpisodeResult {
                env: id,
                combo: l.combo,
                episode: l.episode,
                success: status == Status::Succeeded,
                unserved: false,
                steps: l.env.steps() as u32,
                actions: coin_modules::eval::digest(&l.actions),
            });
        }
        // Episodes of spaces that have waited too long for a module end as unserved.
        let now = Instant::now();
        let expired = |k: usize| served[k] == 0 && now - unserved_since[k] >= cfg.unserved_timeout;
        if (0..6).any(|k| expired(k) && queued[k] > 0) {
            queue.retain(|&(c, i)| {
                let k = cfg.combos[c as usize].obs.index();
                if !expired(k) {
                    return true;
                }
                queued[k] -= 1;
                results.push(EpisodeResult { env: u32::MAX, combo: c, episode: i, success: false, unserved: true, steps: 0, actions: 0 });
                false
            });
        }
        // New episodes fill the free places, from the served spaces only.
        let mut k = 0;
        let startable = |queued: &[u32; 6]| (0..6).any(|s| served[s] != 0 && queued[s] > 0);
        while w.live.len() < cfg.envs.max(1) && k < queue.len() && startable(&queued) {
            let (c, i) = queue[k];
            if !is_served(c) {
                k += 1;
                continue;
            }
            queue.remove(k);
            queued[cfg.combos[c as usize].obs.index()] -= 1;
            let env = Env::new(cfg.combos[c as usize], Split::Eval.seed(i as u64));
            if let Some(j) = &mut journal {
                j.started(c, i)?;
            }
            w.live.insert(next_id, Live { env, actions: Vec::new(), combo: c, episode: i, sent: now });
            to_publish.push(next_id);
            next_id += 1;
        }
        // An observation whose action never came back (a module restarted) is sent again.
        let stale: Vec<u32> = w.live.iter().filter(|(id, l)| now - l.sent > cfg.resend_after && !to_publish.contains(id)).map(|(id, _)| *id).collect();
        n.resent += stale.len() as u32;
        to_publish.extend(stale);
        to_publish.sort_unstable();
        to_publish.dedup();
        if !to_publish.is_empty() {
            w.publish(&to_publish)?;
        }
        for e in &obs_errors {
            n.rejected += read_errors(e, &ports, role)? as u32;
        }
        if let Some(j) = &mut journal {
            for e in &results[journaled..] {
                j.ended(e)?;
            }
            j.flush()?;
        }
        journaled = results.len();
        n.waiting = (0..6).filter(|&k| served[k] == 0).map(|k| queued[k]).sum();
        if last_progress.elapsed() > Duration::from_millis(200) || (results.len() == total && !done_sent) {
            n.lost = crate::transport::message_counts().lost as u32;
            n.latency_us = latency.take();
            send_progress(&[&control.up, &progress_out], &ports, &cfg.combos, &n, &results, total)?;
            status_out.send(&w.status(&mut followed, cfg.combos.len(), &results))?;
            last_progress = Instant::now();
        }
        if results.len() == total && !done_sent {
            send_done(&control, &ports, &results)?;
            done_sent = true;
        }
        if control.stop_requested(&ports)? {
            return Ok(());
        }
        wait(&waitset, &inboxes, Duration::from_millis(50))?;
    }
}

/// Step latencies: every step's since the start, and those since the last progress message.
struct Latency {
    all: hdrhistogram::Histogram<u64>,
    window: hdrhistogram::Histogram<u64>,
}

impl Latency {
    fn new() -> Latency {
        // Microseconds, 3 significant digits, up to an hour.
        let h = || hdrhistogram::Histogram::new_with_bounds(1, 3_600_000_000, 3).expect("valid bounds");
        Latency { all: h(), window: h() }
    }

    fn record(&mut self, d: Duration) {
        let us = (d.as_micros() as u64).clamp(1, 3_600_000_000);
        self.all.record(us).expect("clamped to the bounds");
        self.window.record(us).expect("clamped to the bounds");
    }

    /// [`Progress::latency_us`], and a new window.
    fn take(&mut self) -> [u32; 6] {
        let q = |h: &hdrhistogram::Histogram<u64>, p: f64| h.value_at_quantile(p).min(u32::MAX as u64) as u32;
        let out =
            [q(&self.all, 0.5), q(&self.all, 0.9), q(&self.all, 0.99), self.all.max().min(u32::MAX as u64) as u32, q(&self.window, 0.5), q(&self.window, 0.99)];
        self.window.reset();
        out
    }
}

/// The counters of a [`Progress`] message the worker keeps as it goes.
type Counts = Progress;

fn send_progress(to: &[&Outbox], ports: &Ports, combos: &[Combination], counts: &Counts, results: &[EpisodeResult], total: usize) -> anyhow::Result<()> {
    let mut h = Header::new(Kind::Progress, ports.graph, ports.sender, 0);
    h.rows = 1;
    h.dtype = DType::U32 as u32;
    h.rank = 1;
    h.shape[0] = Progress::WIDTH as u32;
    let mut p = Progress { finished: results.len() as u32, succeeded: results.iter().filter(|r| r.success).count() as u32, total: total as u32, ..*counts };
    for r in results.iter().filter(|r| !r.unserved) {
        let k = combos[r.combo as usize].obs.index();
        p.finished_by_space[k] += 1;
        p.succeeded_by_space[k] += r.success as u32;
    }
    for out in to {
        out.send(h, |w| w.data_u32_mut().copy_from_slice(&p.encode()))?;
    }
    Ok(())
}

fn send_done(control: &Control, ports: &Ports, results: &[EpisodeResult]) -> anyhow::Result<()> {
    let mut h = Header::new(Kind::Done, ports.graph, ports.sender, 0);
    h.rows = results.len() as u32;
    h.dtype = DType::U32 as u32;
    h.rank = 1;
    h.shape[0] = DONE_WIDTH as u32;
    control.up.send(h, |w| {
        for (r, e) in results.iter().enumerate() {
            w.data_u32_mut()[r * DONE_WIDTH..(r + 1) * DONE_WIDTH].copy_from_slice(&e.encode());
        }
    })?;
    Ok(())
}
