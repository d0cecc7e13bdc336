//! A perception process: one observation space's module (with its adapter), loaded alone from
//! a run. It registers with the controller (which checks its output shape), batches every
//! observation message waiting, embeds them in one forward, and publishes the embeddings with
//! each row's prompt turned into token ids for the controller (and, for a controller with a
//! pointer, the module's slots after the embeddings). It ends when the graph stops,
//! or when the controller no longer takes its embeddings (replaced by another module of its
//! space, or unplugged).

use std::time::Duration;

use candle_core::Device;
use coin_env::observation::{INVENTORY_LEN, INVENTORY_ROWS, LIST_ROWS};
use coin_env::{ActionSpace, ObservationSpace};
use coin_modules::CoinTokenizer;
use coin_modules::checkpoint::RunDir;
use coin_modules::perception::{InventoryInput, ObsInput, SENTENCE_SLOTS};
use coin_modules::train::RunManifest;
use iceoryx2::prelude::*;

use super::{Control, read_errors, reject, wait};
use crate::schema::{DType, Header, Invalid, Kind, Registration, Row, View};
use crate::transport::{Ipc, Ports, view};

/// How long the controller may publish no served table before a module takes it for gone.
const CONTROLLER_SILENCE: Duration = Duration::from_secs(30);
/// How long the controller's table may name no module for this space before this one ends:
/// a controller that lost sight of it (its host's link down past the lease) takes it back
/// as soon as it sees it alive, which the first tables after the link returns may not show.
const UNPLUGGED_GRACE: Duration = Duration::from_secs(2);

pub struct PerceptionConfig {
    pub graph: String,
    pub run: std::path::PathBuf,
    pub space: ObservationSpace,
    pub device: Device,
}

/// What one accepted observation row brings.
struct Pending {
    row: Row,
    prompt: Vec<u32>,
}

/// Collects rows of several messages into one model input.
#[derive(Default)]
struct Gather {
    rows: Vec<Pending>,
    tokens: Vec<Vec<u32>>,
    data_f32: Vec<f32>,
    data_u8: Vec<u8>,
    list_mask: Vec<f32>,
    inventory: InventoryInput,
    size: usize,
    /// The tokenizer's padding id.
    pad: u32,
    /// The tokenizer's id of ".", which ends a sentence.
    period: Option<u32>,
}

fn check(v: &View, space: ObservationSpace, image_size: usize) -> Result<(), Invalid> {
    let inv = (INVENTORY_LEN + INVENTORY_ROWS) as u32;
    let want = |dtype, shape: &[u32], aux: u32| -> Result<(), Invalid> {
        v.expect_data(dtype, shape)?;
        if v.header.aux_len != aux {
            return Err(Invalid::Shape(format!("aux of {} f32 per row, expected {aux}", v.header.aux_len)));
        }
        Ok(())
    };
    match space {
        ObservationSpace::Text | ObservationSpace::Symbol => {
            if v.header.dtype != DType::U8 as u32 || v.header.rank != 1 {
                return Err(Invalid::Shape("text observations are u8 [len]".into()));
            }
        }
        ObservationSpace::List => want(DType::F32, &[5, 28], LIST_ROWS as u32 + inv)?,
        ObservationSpace::Grid => want(DType::F32, &[13, 7, 7], inv)?,
        ObservationSpace::TopView | ObservationSpace::SideView => want(DType::U8, &[3, image_size as u32, image_size as u32], inv)?,
    }
    if v.header.prompt_dtype != DType::U8 as u32 {
        return Err(Invalid::Shape("the prompt of an observation is UTF-8 text".into()));
    }
    for (r, row) in v.rows().iter().enumerate() {
        if row.obs_space as usize != space.index() {
            return Err(Invalid::Row { row: r, what: format!("observation space {} on the {space} stream", row.obs_space) });
        }
        if row.action_space as usize >= ActionSpace::ALL.len() {
            return Err(Invalid::Row { row: r, what: format!("action space {} does not exist", row.action_space) });
        }
        if row.prompt_len as u32 > v.header.prompt_width || (space.is_text() && row.data_len as usize > v.header.row_elems()) {
            return Err(Invalid::Row { row: r, what: "a length past its section".into() });
        }
        if std::str::from_utf8(v.prompt_bytes(r)).is_err() {
            return Err(Invalid::Row { row: r, what: "the instruction is not UTF-8".into() });
        }
    }
    v.expect_finite()
}

pub fn run(cfg: PerceptionConfig) -> anyhow::Result<()> {
    let role = format!("perception:{}", cfg.space);
    let ports = Ports::new(&cfg.graph, &format!("perception-{}", cfg.space))?;
    let run = RunDir(cfg.run.clone());
    let manifest = RunManifest::read(&run)?;
    let modules = manifest.modules(&run)?;
    let (module, _) = coin_modules::model::load_perception(&modules.module("perception", Some(cfg.space.name())), &cfg.device, true)?;
    if module.reads_instruction() {
        anyhow::bail!(
            "the {} module of {} reads the instruction (model.film), which the process graph does not carry to a perception process; play it with `coin eval`",
            cfg.space,
            run.0.display()
        );
    }
    let tokenizer = CoinTokenizer::from_file(&run.tokenizer())?;
    let descriptions: Vec<Vec<u32>> = ActionSpace::ALL.iter().map(|a| tokenizer.encode(&a.description())).collect::<Result<_, _>>()?;
    let image_size = manifest.config.model.image_size;
    // Looked up once: `period_id` runs the tokenizer.
    let (pad, period) = (tokenizer.pad_id(), tokenizer.period_id());
    let d = manifest.config.d();
    let l = manifest.config.model.obs_tokens;
    // A controller with a pointer reads this module's slots too, after the pooled vectors.
    let slots = if manifest.config.model.pointer { module.slot_count() } else { 0 };

    let patience = Duration::from_secs(30);
    let control = Control::open(&ports)?;
    let inbox = ports.inbox(&ports.open("obs", cfg.space.name(), patience)?)?;
    let errors = ports.outbox(&ports.open("error", &format!("obs-{}", cfg.space.name()), patience)?, 4096)?;
    let out = ports.outbox(&ports.open("emb", cfg.space.name(), patience)?, 256 * ((l + slots) * d * 4 + slots * 4 + 512))?;
    let emb_errors = ports.inbox(&ports.open("error", &format!("emb-{}", cfg.space.name()), patience)?)?;
    let served = ports.inbox(&ports.open("served", "all", patience)?)?;
    let register = ports.client(&ports.open_service("register", "controller", patience)?)?;
    let waitset = WaitSetBuilder::new().create::<Ipc>().map_err(|e| anyhow::anyhow!("a wait set: {e:?}"))?;
    let _g1 = waitset.attach_notification(&inbox.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let _g2 = waitset.attach_notification(&control.down.listener).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let checkpoint = modules.module("perception", Some(cfg.space.name())).join("model.safetensors");
    let registration = Registration::Plug {
        space: cfg.space.name().into(),
        obs_tokens: l,
        d,
        slots,
        sender: ports.sender,
        node: ports.node.id().to_string(),
        checkpoint_sha256: coin_modules::checkpoint::sha256_file(&checkpoint)?,
    };
    let plug = || -> anyhow::Result<()> {
        let reply = super::register(&register, &ports, &registration, patience)?;
        if !reply.accepted {
            anyhow::bail!("the controller refused the {} module of {}: {}", cfg.space, cfg.run.display(), reply.message);
        }
        eprintln!("[{role}] {} ({:#x})", reply.message, ports.sender);
        Ok(())
    };
    plug()?;
    control.ready(&ports, &role)?;
    let mut accepted = std::time::Instant::now();
    // The controller whose table named this module (None until one has).
    let mut serving: Option<u64> = None;

    let mut heard = std::time::Instant::now();
    // Since when the controller's table names no module for this space (see below).
    let mut unserved_since: Option<std::time::Instant> = None;
    loop {
        if let Some(now) = super::latest_served(&served, ports.graph)? {
            heard = std::time::Instant::now();
            let by = now.by_space[cfg.space.index()];
            let mine = by == ports.sender;
            if by != 0 {
                unserved_since = None;
            }
            if mine {
                serving = Some(now.controller);
            } else if serving.is_some_and(|c| c != now.controller) {
                // A restarted controller knows no module yet: register with it again.
                eprintln!("[{role}] a new controller ({:#x}) is serving; registering again", now.controller);
                plug()?;
                (serving, accepted) = (None, std::time::Instant::now());
            } else if by == 0 && serving.is_some() && unserved_since.get_or_insert_with(std::time::Instant::now).elapsed() < UNPLUGGED_GRACE {
                // None named: unplugged, or out of the controller's reach a while (another
                // host's link was down), after which it takes this module back.
            } else if serving.is_some() || accepted.elapsed() > Duration::from_secs(5) {
                // The controller that took this module names another for its space, or none.
                eprintln!("[{role}] the controller no longer takes this module's embeddings (replaced or unplugged); ending");
                return Ok(());
            }
        }
        // A module plugged in by a tool has no launcher to stop it: it ends with the controller.
        if heard.elapsed() > CONTROLLER_SILENCE {
            anyhow::bail!("no word from the controller for {CONTROLLER_SILENCE:?}: the graph is gone");
        }
        let mut g = Gather { size: image_size, pad, period, ..Default::default() };
        while let Some(s) = inbox.receive()? {
            let v = match view(&s, ports.graph, Kind::Observation, Some(cfg.space.index() as u32)).and_then(|v| check(&v, cfg.space, image_size).map(|_| v)) {
                Ok(v) => v,
                Err(why) => {
                    reject(&errors, &ports, &role, &s, &why)?;
                    continue;
                }
            };
            let per = v.header.row_elems();
            let aux = v.header.aux_len as usize;
            let mut texts = Vec::new();
            if cfg.space.is_text() {
                for (r, row) in v.rows().iter().enumerate() {
                    let bytes = &v.data_u8()[r * per..r * per + row.data_len as usize];
                    texts.push(tokenizer.encode(std::str::from_utf8(bytes).unwrap_or(""))?);
                }
                // One slot a sentence: a text of more sentences than a world's has no slot for some.
                if let Some((r, n)) = texts.iter().map(|t| ObsInput::sentences(t, period)).enumerate().find(|&(_, n)| slots > 0 && n > SENTENCE_SLOTS) {
                    let why = Invalid::Row { row: r, what: format!("an observation of {n} sentences; the world's have at most {SENTENCE_SLOTS}") };
                    reject(&errors, &ports, &role, &s, &why)?;
                    continue;
                }
            }
            let mut prompts = Vec::new();
            for (r, row) in v.rows().iter().enumerate() {
                let text = std::str::from_utf8(v.prompt_bytes(r)).expect("checked");
                let mut p = tokenizer.encode(text)?;
                p.extend(&descriptions[row.action_space as usize]);
                prompts.push(p);
            }
            match cfg.space {
                ObservationSpace::Text | ObservationSpace::Symbol => g.tokens.extend(texts),
                ObservationSpace::List => {
                    g.data_f32.extend_from_slice(v.data_f32());
                    for r in 0..v.rows().len() {
                        let a = &v.aux_f32()[r * aux..(r + 1) * aux];
                        g.list_mask.extend_from_slice(&a[..LIST_ROWS]);
                        g.inventory.rows.extend_from_slice(&a[LIST_ROWS..LIST_ROWS + INVENTORY_LEN]);
                        g.inventory.mask.extend_from_slice(&a[LIST_ROWS + INVENTORY_LEN..]);
                    }
                }
                _ => {
                    if cfg.space == ObservationSpace::Grid {
                        g.data_f32.extend_from_slice(v.data_f32());
                    } else {
                        g.data_u8.extend_from_slice(v.data_u8());
                    }
                    for r in 0..v.rows().len() {
                        let a = &v.aux_f32()[r * aux..(r + 1) * aux];
                        g.inventory.rows.extend_from_slice(&a[..INVENTORY_LEN]);
                        g.inventory.mask.extend_from_slice(&a[INVENTORY_LEN..]);
                    }
                }
            }
            for (row, prompt) in v.rows().iter().zip(prompts) {
                g.rows.push(Pending { row: *row, prompt });
            }
        }
        if !g.rows.is_empty() {
            let started = std::time::Instant::now();
            let input = g.input(cfg.space);
            let o = module.observe(&input, &cfg.device, slots > 0)?;
            let emb = o.joined()?.flatten_all()?.to_vec1::<f32>()?;
            let mask = match &o.slots {
                Some((_, m)) => m.flatten_all()?.to_vec1::<f32>()?,
                None => Vec::new(),
            };
            let mut h = Header::new(Kind::Embedding, ports.graph, ports.sender, cfg.space.index() as u32);
            h.rows = g.rows.len() as u32;
            h.prompt_width = g.rows.iter().map(|p| p.prompt.len()).max().unwrap_or(0) as u32;
            h.prompt_dtype = DType::U32 as u32;
            h.dtype = DType::F32 as u32;
            h.rank = 2;
            h.shape[..2].copy_from_slice(&[(l + slots) as u32, d as u32]);
            h.aux_len = slots as u32;
            out.send(h, |w| {
                let pw = h.prompt_width as usize;
                for (r, p) in g.rows.iter().enumerate() {
                    w.rows_mut()[r] = Row { prompt_len: p.prompt.len() as u16, data_len: ((l + slots) * d) as u16, ..p.row };
                    w.prompt_u32_mut()[r * pw..r * pw + p.prompt.len()].copy_from_slice(&p.prompt);
                }
                w.data_f32_mut().copy_from_slice(&emb);
                w.aux_f32_mut().copy_from_slice(&mask);
            })?;
            control.work.borrow_mut().record(g.rows.len(), started.elapsed());
        }
        read_errors(&emb_errors, &ports, &role)?;
        if control.stop_requested(&ports)? {
            return Ok(());
        }
        wait(&waitset, &[&inbox, &control.down], Duration::from_millis(200))?;
    }
}

impl Gather {
    fn input(&mut self, space: ObservationSpace) -> ObsInput {
        let inventory = std::mem::take(&mut self.inventory);
        match space {
            ObservationSpace::Text | ObservationSpace::Symbol => ObsInput::tokens(&self.tokens, self.pad, self.period),
            ObservationSpace::List => ObsInput::List { rows: std::mem::take(&mut self.data_f32), mask: std::mem::take(&mut self.list_mask), inventory },
            ObservationSpace::Grid => ObsInput::Grid { cells: std::mem::take(&mut self.data_f32), inventory },
            ObservationSpace::TopView | ObservationSpace::SideView => ObsInput::Image { pixels: std::mem::take(&mut self.data_u8), size: self.size, inventory },
        }
    }
}
