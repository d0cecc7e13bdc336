//! The controller process: consumes the embedding stream of every observation space, runs
//! one batched forward for all the environments whose embeddings have arrived (whatever their
//! spaces), and publishes the action embeddings per action space.

use std::collections::BTreeMap;
use std::time::Duration;

use candle_core::{Device, Tensor};
use coin_env::{ActionSpace, ObservationSpace};
use coin_modules::checkpoint::RunDir;
use coin_modules::controller::Prompts;
use coin_modules::train::RunManifest;
use iceoryx2::prelude::*;

use super::{Control, read_errors, reject, wait};
use crate::schema::{DType, Header, Invalid, Kind, Row};
use crate::transport::{Inbox, Ipc, Outbox, Ports, view};

pub struct ControllerConfig {
    pub graph: String,
    pub run: std::path::PathBuf,
    pub obs_spaces: Vec<ObservationSpace>,
    pub action_spaces: Vec<ActionSpace>,
    pub device: Device,
    /// Most environments in one forward.
    pub max_batch: usize,
}

pub fn run(cfg: ControllerConfig) -> anyhow::Result<()> {
    let role = "controller";
    let ports = Ports::new(&cfg.graph, "controller")?;
    let run = RunDir(cfg.run.clone());
    let manifest = RunManifest::read(&run)?;
    let modules = manifest.modules(&run)?;
    let m = &manifest.config.model;
    let (controller, _) = coin_modules::model::load_controller(&modules.module("controller", None), &cfg.device, true, m.action_tokens, m.obs_tokens, 0)?;
    let (l, d, q) = (m.obs_tokens, manifest.config.d(), m.action_tokens);
    let vocab = controller.cfg.vocab_size as u32;

    let patience = Duration::from_secs(30);
    let control = Control::open(&ports)?;
    let mut inputs: Vec<(ObservationSpace, Inbox, Outbox)> = Vec::new();
    for &s in &cfg.obs_spaces {
        let inbox = ports.inbox(&ports.open("emb", s.name(), patience)?)?;
        let errors = ports.outbox(&ports.open("error", &format!("emb-{}", s.name()), patience)?, 4096)?;
        inputs.push((s, inbox, errors));
    }
    let mut outputs: BTreeMap<ActionSpace, (Outbox, Inbox)> = BTreeMap::new();
    for &a in &cfg.action_spaces {
        let out = ports.outbox(&ports.open("actemb", a.name(), patience)?, cfg.max_batch * (q * d * 4 + 64))?;
        let errors = ports.inbox(&ports.open("error", &format!("actemb-{}", a.name()), patience)?)?;
        outputs.insert(a, (out, errors));
    }
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| anyhow::anyhow!("a wait set: {e:?}"))?;
    let mut guards = Vec::new();
    for (_, inbox, _) in &inputs {
        guards.push(waitset.attach_notification(&inbox.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?);
    }
    guards.push(waitset.attach_notification(&control.down.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?);
    control.ready(&ports, role)?;

    loop {
        // Everything that has arrived, up to a batch.
        let mut rows: Vec<Row> = Vec::new();
        let mut prompts: Vec<Vec<u32>> = Vec::new();
        let mut obs: Vec<f32> = Vec::new();
        for (space, inbox, errors) in &inputs {
            while rows.len() < cfg.max_batch {
                let Some(s) = inbox.receive()? else { break };
                let checked = view(&s, ports.graph, Kind::Embedding, Some(space.index() as u32)).and_then(|v| {
                    v.expect_data(DType::F32, &[l as u32, d as u32])?;
                    if v.header.prompt_dtype != DType::U32 as u32 {
                        return Err(Invalid::Shape("embedding prompts are token ids".into()));
                    }
                    for (r, row) in v.rows().iter().enumerate() {
                        if row.action_space as usize >= ActionSpace::ALL.len()
                            || !cfg.action_spaces.contains(&ActionSpace::ALL[row.action_space as usize])
                        {
                            return Err(Invalid::Row { row: r, what: format!("action space {} has no head in this graph", row.action_space) });
                        }
                        let p = v.prompt_tokens(r);
                        if p.len() as u32 > v.header.prompt_width || p.iter().any(|&t| t >= vocab) {
                            return Err(Invalid::Row { row: r, what: "a prompt token outside the vocabulary".into() });
                        }
                        if l + p.len() + q > controller.cfg.n_positions {
                            return Err(Invalid::Row { row: r, what: format!("a prompt of {} tokens is too long", p.len()) });
                        }
                    }
                    v.expect_finite()?;
                    Ok(v)
                });
                match checked {
                    Ok(v) => {
                        for (r, row) in v.rows().iter().enumerate() {
                            rows.push(*row);
                            prompts.push(v.prompt_tokens(r).to_vec());
                        }
                        obs.extend_from_slice(v.data_f32());
                    }
                    Err(why) => reject(errors, &ports, role, &s, &why)?,
                }
            }
        }
        if !rows.is_empty() {
            let b = rows.len();
            let x = Tensor::from_vec(obs, (b, l, d), &cfg.device)?;
            let emb = controller.forward(&x, &Prompts::new(&prompts))?.flatten_all()?.to_vec1::<f32>()?;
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
        }
        for (_, errors) in outputs.values() {
            read_errors(errors, &ports, role)?;
        }
        if control.stop_requested(ports.graph)? {
            return Ok(());
        }
        let all: Vec<&Inbox> = inputs.iter().map(|(_, i, _)| i).chain([&control.down]).collect();
        if inputs.iter().all(|(_, i, _)| !i.subscriber.has_samples().unwrap_or(false)) {
            wait(&waitset, &all, Duration::from_millis(200))?;
        }
    }
}
