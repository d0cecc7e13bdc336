//! An action-head process: one action space's head, loaded alone from a run; it turns every
//! waiting action-embedding message into greedy actions, one forward for all of them, and
//! between those answers gradient requests on its frozen weights (`grad/head/<space>`).

use std::time::Duration;

use candle_core::{Device, Tensor};
use coin_env::ActionSpace;
use coin_modules::action_head::ActionHead;
use coin_modules::checkpoint::RunDir;
use coin_modules::train::RunManifest;
use iceoryx2::prelude::*;

use super::{Control, read_errors, reject, wait};
use crate::schema::{DType, Header, Invalid, Kind, Row, View};
use crate::transport::{Ipc, Ports, Request, Server, view};

pub struct HeadConfig {
    pub graph: String,
    pub run: std::path::PathBuf,
    pub space: ActionSpace,
    pub device: Device,
}

pub fn run(cfg: HeadConfig) -> anyhow::Result<()> {
    let role = format!("action_head:{}", cfg.space);
    let ports = Ports::new(&cfg.graph, &format!("action-head-{}", cfg.space))?;
    let run = RunDir(cfg.run.clone());
    let manifest = RunManifest::read(&run)?;
    let modules = manifest.modules(&run)?;
    let (head, _) = coin_modules::model::load_action_head(&modules.module("action_head", Some(cfg.space.name())), &cfg.device, true)?;
    let (q, d) = (manifest.config.model.action_tokens, manifest.config.d());

    let patience = Duration::from_secs(30);
    let control = Control::open(&ports)?;
    let inbox = ports.inbox(&ports.open("actemb", cfg.space.name(), patience)?)?;
    let errors = ports.outbox(&ports.open("error", &format!("actemb-{}", cfg.space.name()), patience)?, 4096)?;
    let out = ports.outbox(&ports.open("action", cfg.space.name(), patience)?, 256 * 32)?;
    let action_errors = ports.inbox(&ports.open("error", &format!("action-{}", cfg.space.name()), patience)?)?;
    let grad = ports.server(&ports.open_service("grad", &format!("head/{}", cfg.space.name()), patience)?)?;
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| anyhow::anyhow!("a wait set: {e:?}"))?;
    let _g1 = waitset.attach_notification(&inbox.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _g2 = waitset.attach_notification(&control.down.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _g3 = waitset.attach_notification(&grad.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    control.ready(&ports, &role)?;

    loop {
        let mut rows: Vec<Row> = Vec::new();
        let mut emb: Vec<f32> = Vec::new();
        while let Some(s) = inbox.receive()? {
            let checked = view(&s, ports.graph, Kind::ActionEmbedding, Some(cfg.space.index() as u32)).and_then(|v| {
                v.expect_data(DType::F32, &[q as u32, d as u32])?;
                if let Some(r) = v.rows().iter().position(|row| row.action_space as usize != cfg.space.index()) {
                    return Err(Invalid::Row { row: r, what: format!("action space {} on the {} stream", v.rows()[r].action_space, cfg.space) });
                }
                v.expect_finite()?;
                Ok(v)
            });
            match checked {
                Ok(v) => {
                    rows.extend_from_slice(v.rows());
                    emb.extend_from_slice(v.data_f32());
                }
                Err(why) => reject(&errors, &ports, &role, &s, &why)?,
            }
        }
        if !rows.is_empty() {
            let n = rows.len();
            let started = std::time::Instant::now();
            let logits = head.forward(&Tensor::from_vec(emb, (n, q, d), &cfg.device)?)?;
            let actions = logits.argmax(1)?.to_vec1::<u32>()?;
            let mut h = Header::new(Kind::Action, ports.graph, ports.sender, cfg.space.index() as u32);
            h.rows = n as u32;
            h.dtype = DType::U32 as u32;
            h.rank = 1;
            h.shape[0] = 1;
            out.send(h, |w| {
                for (k, row) in rows.iter().enumerate() {
                    w.rows_mut()[k] = Row { prompt_len: 0, data_len: 1, ..*row };
                }
                w.data_u32_mut().copy_from_slice(&actions);
            })?;
            control.work.borrow_mut().record(n, started.elapsed());
        }
        if let Some(req) = grad.receive()?
            && let Err(e) = serve_gradient(&grad, &req, &ports, &head, cfg.space, (q, d), &cfg.device)
        {
            eprintln!("[{role}] could not answer a gradient request (its client gone?): {e:#}");
        }
        read_errors(&action_errors, &ports, &role)?;
        if control.stop_requested(&ports)? {
            return Ok(());
        }
        if !inbox.subscriber.has_samples().unwrap_or(false) && !grad.has_requests() {
            wait(&waitset, &[&inbox, &control.down], Duration::from_millis(200))?;
            grad.drain_events();
        }
    }
}

/// Answers a head-gradient request (action embeddings, the expert action as the one-token
/// prompt) with `∂loss/∂emb` and per-row `[loss, greedy action]`, or refuses it.
fn serve_gradient(
    server: &Server,
    req: &Request,
    ports: &Ports,
    head: &ActionHead,
    space: ActionSpace,
    (q, d): (usize, usize),
    device: &Device,
) -> anyhow::Result<()> {
    let answer = (|| -> anyhow::Result<(Vec<Row>, coin_modules::plug::HeadAnswer)> {
        let v = View::new(req.user_header(), req.payload(), ports.graph, Kind::GradHead, Some(space.index() as u32))?;
        v.expect_data(DType::F32, &[q as u32, d as u32])?;
        if v.header.prompt_dtype != DType::U32 as u32 || v.header.prompt_width != 1 || v.rows().iter().any(|r| r.prompt_len != 1) {
            return Err(Invalid::Shape("a head-gradient request carries each row's expert action as a one-element u32 prompt".into()).into());
        }
        v.expect_finite()?;
        let n = v.rows().len();
        let targets: Vec<u32> = (0..n).map(|r| v.prompt_tokens(r)[0]).collect();
        let emb = Tensor::from_slice(v.data_f32(), (n, q, d), device)?;
        Ok((v.rows().to_vec(), coin_modules::gradients::head_loss_grad(head, &emb, &targets)?))
    })();
    match answer {
        Ok((rows, a)) => {
            let mut h = Header::new(Kind::GradHeadReply, ports.graph, ports.sender, space.index() as u32);
            h.rows = rows.len() as u32;
            h.dtype = DType::F32 as u32;
            h.rank = 2;
            h.shape[..2].copy_from_slice(&[q as u32, d as u32]);
            h.aux_len = 2;
            let g = a.grad.flatten_all()?.to_vec1::<f32>()?;
            server.respond(req, h, |w| {
                for (k, r) in rows.iter().enumerate() {
                    w.rows_mut()[k] = Row { prompt_len: 0, data_len: (q * d) as u16, ..*r };
                    w.aux_f32_mut()[2 * k..2 * k + 2].copy_from_slice(&[a.losses[k], a.greedy[k] as f32]);
                }
                w.data_f32_mut().copy_from_slice(&g);
            })
        }
        Err(e) => {
            eprintln!("[action_head:{space}] refused a gradient request: {e:#}");
            server.refuse(req, ports.graph, ports.sender, &format!("{e:#}"))
        }
    }
}
