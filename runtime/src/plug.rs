//! Hot-plug from outside a running graph: the graph's frozen controller and action heads as a
//! [`FrozenRest`] over their gradient services (a trainer holds only its own module), and
//! plugging, replacing and removing perception modules.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::Tensor;
use coin_env::{ActionSpace, ObservationSpace};
use coin_modules::controller::Prompts;
use coin_modules::perception::Observation;
use coin_modules::plug::{FrozenRest, HeadAnswer};
use coin_modules::{ModelError, Result as ModelResult};

use crate::roles::{latest_served, register};
use crate::schema::{DType, Header, Kind, Progress, Registration, RegistrationReply, Row, View};
use crate::transport::{Client, Inbox, Ports, Reply};

/// A tool's connection to a running graph.
pub struct Remote {
    pub ports: Ports,
    register: Client,
    controller: Client,
    heads: BTreeMap<ActionSpace, Client>,
    served: Inbox,
    progress: Inbox,
    /// Longest wait for one gradient answer.
    pub timeout: Duration,
}

impl Remote {
    /// Connects to graph `graph`, waiting up to `patience` for its services.
    pub fn connect(graph: &str, patience: Duration) -> anyhow::Result<Remote> {
        let ports = Ports::new(graph, &format!("plug-{}", std::process::id()))?;
        let register = ports.client(&ports.open_service("register", "controller", patience)?)?;
        let controller = ports.client(&ports.open_service("grad", "controller", patience)?)?;
        let described = crate::roles::register(&register, &ports, &Registration::Describe, patience)?;
        let mut heads = BTreeMap::new();
        for name in &described.action_spaces {
            let a: ActionSpace = name.parse().map_err(|e| anyhow::anyhow!("the controller names an unknown action space: {e}"))?;
            heads.insert(a, ports.client(&ports.open_service("grad", &format!("head/{name}"), patience)?)?);
        }
        let served = ports.inbox(&ports.open("served", "all", patience)?)?;
        let progress = ports.inbox(&ports.open("progress", "all", patience)?)?;
        Ok(Remote { ports, register, controller, heads, served, progress, timeout: Duration::from_secs(60) })
    }

    /// The action spaces the graph has heads for.
    pub fn action_spaces(&self) -> Vec<ActionSpace> {
        self.heads.keys().copied().collect()
    }

    /// What the controller is: its run, its input shape, its weights' digest, who serves what.
    pub fn describe(&self) -> anyhow::Result<RegistrationReply> {
        register(&self.register, &self.ports, &Registration::Describe, Duration::from_secs(10))
    }

    /// Unplugs the module of `space`.
    pub fn remove(&self, space: ObservationSpace) -> anyhow::Result<RegistrationReply> {
        let r = register(&self.register, &self.ports, &Registration::Remove { space: space.name().into() }, Duration::from_secs(10))?;
        if !r.accepted {
            anyhow::bail!("the controller did not unplug {space}: {}", r.message);
        }
        Ok(r)
    }

    /// The sender serving each observation space, from a table the controller publishes after
    /// this call (it does every 200 ms).
    pub fn served(&mut self) -> anyhow::Result<[u64; 6]> {
        latest_served(&self.served, self.ports.graph)?;
        let deadline = Instant::now() + Duration::from_secs(2);
        loop {
            if let Some(s) = latest_served(&self.served, self.ports.graph)? {
                return Ok(s.by_space);
            }
            if Instant::now() > deadline {
                anyhow::bail!("the controller of graph '{}' publishes no served table (is it running?)", self.ports.graph_name);
            }
            let _ = self.served.listener.timed_wait(|_| {}, Duration::from_millis(50));
        }
    }

    /// The env worker's newest counters, if any came since the last call.
    pub fn progress(&self) -> anyhow::Result<Option<Progress>> {
        let mut latest = None;
        while let Some(s) = self.progress.receive()? {
            if let Ok(v) = crate::transport::view(&s, self.ports.graph, Kind::Progress, None) {
                latest = Progress::decode(v.data_u32()).or(latest);
            }
        }
        Ok(latest)
    }

    /// Starts a perception process of `space` from `run` for this graph, detached (it ends with
    /// the graph, or when it is replaced or removed), its log in `log`; waits until the
    /// controller serves `space` from it and returns its sender id.
    pub fn plug(&mut self, coin: &Path, space: ObservationSpace, run: &Path, device: &str, log: &Path, patience: Duration) -> anyhow::Result<u64> {
        let before = self.served()?[space.index()];
        let file = std::fs::File::create(log).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", log.display()))?;
        let mut child = spawn_perception(coin, &self.ports.graph_name, space, run, device, file)?;
        let start = Instant::now();
        loop {
            let now = self.served()?[space.index()];
            if now != 0 && now != before {
                return Ok(now);
            }
            if let Some(status) = child.try_wait()? {
                let tail = std::fs::read_to_string(log).unwrap_or_default();
                anyhow::bail!("the {space} module ended before it was plugged in ({status}): {}", tail.trim());
            }
            if start.elapsed() > patience {
                let _ = child.kill();
                anyhow::bail!("the {space} module was not plugged in within {patience:?}; see {}", log.display());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The controller's token embeddings `[vocab, d]`, which a new Text or Symbol module
    /// starts from (as it does in process).
    pub fn token_embeddings(&self) -> ModelResult<Tensor> {
        let h = Header::new(Kind::TokenTable, self.ports.graph, self.ports.sender, 0);
        let reply = self.call(&self.controller, h, |_| {})?;
        let (rows, d) = (reply.user_header().rows as usize, reply.user_header().shape[0]);
        let (table, _) = reply_data(&reply, self.ports.graph, Kind::TokenTableReply, rows, &[d])?;
        Ok(Tensor::from_vec(table, (rows, d as usize), &candle_core::Device::Cpu)?)
    }

    fn call(&self, client: &Client, h: Header, fill: impl FnOnce(&mut crate::schema::Writer)) -> ModelResult<Reply> {
        client.call(h, fill, self.timeout).map_err(|e| ModelError::Service(format!("{e:#}")))
    }
}

/// A perception process of `space` for `graph`: its own process group and no death signal, so
/// it outlives the tool that started it; it stops with the graph.
fn spawn_perception(coin: &Path, graph: &str, space: ObservationSpace, run: &Path, device: &str, log: std::fs::File) -> anyhow::Result<Child> {
    use std::os::unix::process::CommandExt;
    let err = log.try_clone()?;
    Command::new(coin)
        .args(["serve", "perception", "--space", space.name(), "--graph", graph, "--device", device])
        .arg("--run")
        .arg(run)
        .env("RAYON_NUM_THREADS", std::env::var("COIN_PROCESS_THREADS").unwrap_or_else(|_| "1".into()))
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .process_group(0)
        .spawn()
        .map_err(|e| anyhow::anyhow!("starting {} serve perception: {e}", coin.display()))
}

/// An embedding-shaped request: its header and sections.
struct EmbeddingRequest {
    header: Header,
    rows: Vec<Row>,
    data: Vec<f32>,
    aux: Vec<f32>,
}

impl EmbeddingRequest {
    fn fill(&self, w: &mut crate::schema::Writer, prompts: &Prompts) {
        w.rows_mut().copy_from_slice(&self.rows);
        w.prompt_u32_mut().copy_from_slice(&prompts.ids);
        w.data_f32_mut().copy_from_slice(&self.data);
        w.aux_f32_mut().copy_from_slice(&self.aux);
    }
}

/// An embedding-shaped request of what a module sends, `obs`: f32 `[L + S, d]` rows with
/// token prompts, aux the slots' mask `[S]` and then each of `extra` (`[n, ...]`) row by row.
fn embedding_request(
    kind: Kind,
    ports: &Ports,
    obs: &Observation,
    prompts: &Prompts,
    spaces: &[ActionSpace],
    extra: &[&Tensor],
) -> ModelResult<EmbeddingRequest> {
    let joined = obs.joined()?;
    let (n, ls, d) = joined.dims3()?;
    let mut parts = Vec::new();
    if let Some((_, m)) = &obs.slots {
        parts.push(m.to_vec2::<f32>()?);
    }
    for t in extra {
        parts.push(t.flatten_from(1)?.to_vec2::<f32>()?);
    }
    let aux: Vec<f32> = (0..n).flat_map(|r| parts.iter().flat_map(move |p| p[r].iter().copied())).collect();
    let mut h = Header::new(kind, ports.graph, ports.sender, 0);
    h.rows = n as u32;
    h.prompt_width = prompts.width as u32;
    h.prompt_dtype = DType::U32 as u32;
    h.dtype = DType::F32 as u32;
    h.rank = 2;
    h.shape[..2].copy_from_slice(&[ls as u32, d as u32]);
    h.aux_len = (aux.len() / n.max(1)) as u32;
    Ok(EmbeddingRequest { header: h, rows: rows_for(spaces, prompts, ls * d), data: joined.flatten_all()?.to_vec1::<f32>()?, aux })
}

fn rows_for(spaces: &[ActionSpace], prompts: &Prompts, data_len: usize) -> Vec<Row> {
    spaces
        .iter()
        .enumerate()
        .map(|(r, a)| Row {
            env: r as u32,
            step: 0,
            obs_space: 0,
            action_space: a.index() as u16,
            prompt_len: prompts.lens[r] as u16,
            data_len: data_len as u16,
        })
        .collect()
}

/// The f32 data of a reply of `kind` with `rows` rows of `shape`.
fn reply_data(reply: &Reply, graph: u64, kind: Kind, rows: usize, shape: &[u32]) -> ModelResult<(Vec<f32>, Vec<f32>)> {
    let v = View::new(reply.user_header(), reply.payload(), graph, kind, None).map_err(|e| ModelError::Service(e.to_string()))?;
    v.expect_data(DType::F32, shape).map_err(|e| ModelError::Service(e.to_string()))?;
    if v.rows().len() != rows {
        return Err(ModelError::Service(format!("an answer of {} rows to a request of {rows}", v.rows().len())));
    }
    Ok((v.data_f32().to_vec(), v.aux_f32().to_vec()))
}

impl FrozenRest for Remote {
    fn forward(&mut self, obs: &Observation, prompts: &Prompts, spaces: &[ActionSpace]) -> ModelResult<(Tensor, Option<Tensor>)> {
        let (n, _, d) = obs.pooled.dims3()?;
        let req = embedding_request(Kind::GradForward, &self.ports, obs, prompts, spaces, &[])?;
        let reply = self.call(&self.controller, req.header, |w| req.fill(w, prompts))?;
        let q = reply.user_header().shape[0];
        let (emb, logits) = reply_data(&reply, self.ports.graph, Kind::GradForwardReply, n, &[q, d as u32])?;
        let dev = obs.pooled.device();
        let logits = match &obs.slots {
            Some((_, m)) if logits.len() == m.elem_count() => Some(Tensor::from_vec(logits, m.dims(), dev)?),
            Some(_) => {
                return Err(ModelError::Service(format!(
                    "{} pointer logits for {n} rows of {} slots",
                    logits.len(),
                    obs.slots.as_ref().map_or(0, |(_, m)| m.elem_count() / n.max(1))
                )));
            }
            None => None,
        };
        Ok((Tensor::from_vec(emb, (n, q as usize, d), dev)?, logits))
    }

    fn head(&mut self, space: ActionSpace, emb: &Tensor, targets: &[u32]) -> ModelResult<HeadAnswer> {
        let client = self.heads.get(&space).ok_or_else(|| ModelError::Service(format!("the graph has no action head for {space}")))?;
        let (n, q, d) = emb.dims3()?;
        let mut h = Header::new(Kind::GradHead, self.ports.graph, self.ports.sender, space.index() as u32);
        h.rows = n as u32;
        h.prompt_width = 1;
        h.prompt_dtype = DType::U32 as u32;
        h.dtype = DType::F32 as u32;
        h.rank = 2;
        h.shape[..2].copy_from_slice(&[q as u32, d as u32]);
        let data = emb.flatten_all()?.to_vec1::<f32>()?;
        let reply = self.call(client, h, |w| {
            for r in 0..n {
                w.rows_mut()[r] = Row { env: r as u32, step: 0, obs_space: 0, action_space: space.index() as u16, prompt_len: 1, data_len: (q * d) as u16 };
            }
            w.prompt_u32_mut().copy_from_slice(targets);
            w.data_f32_mut().copy_from_slice(&data);
        })?;
        let (grad, aux) = reply_data(&reply, self.ports.graph, Kind::GradHeadReply, n, &[q as u32, d as u32])?;
        if aux.len() != 2 * n {
            return Err(ModelError::Service(format!("a head answer with {} aux values for {n} rows", aux.len())));
        }
        Ok(HeadAnswer {
            losses: aux.iter().step_by(2).copied().collect(),
            greedy: aux.iter().skip(1).step_by(2).map(|&a| a as u32).collect(),
            grad: Tensor::from_vec(grad, (n, q, d), emb.device())?,
        })
    }

    fn vjp(
        &mut self,
        obs: &Observation,
        prompts: &Prompts,
        spaces: &[ActionSpace],
        upstream: &Tensor,
        pointer_upstream: Option<&Tensor>,
    ) -> ModelResult<Tensor> {
        let zeros;
        let pointer_upstream = match (&obs.slots, pointer_upstream) {
            (Some(_), Some(p)) => Some(p),
            (Some((_, m)), None) => {
                zeros = m.zeros_like()?;
                Some(&zeros)
            }
            (None, _) => None,
        };
        let extra: Vec<&Tensor> = std::iter::once(upstream).chain(pointer_upstream).collect();
        let req = embedding_request(Kind::GradVjp, &self.ports, obs, prompts, spaces, &extra)?;
        let (n, ls, d) = (req.header.rows as usize, req.header.shape[0], req.header.shape[1]);
        let reply = self.call(&self.controller, req.header, |w| req.fill(w, prompts))?;
        let (g, _) = reply_data(&reply, self.ports.graph, Kind::GradVjpReply, n, &[ls, d])?;
        Ok(Tensor::from_vec(g, (n, ls as usize, d as usize), obs.pooled.device())?)
    }
}
