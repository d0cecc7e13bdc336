//! An action-head process: one action space's head, loaded alone from a run; it turns every
//! waiting action-embedding message into greedy actions, one forward for all of them.

use std::time::Duration;

use candle_core::{Device, Tensor};
use coin_env::ActionSpace;
use coin_modules::checkpoint::RunDir;
use coin_modules::train::RunManifest;
use iceoryx2::prelude::*;

use super::{Control, read_errors, reject, wait};
use crate::schema::{DType, Header, Invalid, Kind, Row};
use crate::transport::{Ipc, Ports, view};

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
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| anyhow::anyhow!("a wait set: {e:?}"))?;
    let _g1 = waitset.attach_notification(&inbox.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _g2 = waitset.attach_notification(&control.down.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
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
        }
        read_errors(&action_errors, &ports, &role)?;
        if control.stop_requested(ports.graph)? {
            return Ok(());
        }
        wait(&waitset, &[&inbox, &control.down], Duration::from_millis(200))?;
    }
}
