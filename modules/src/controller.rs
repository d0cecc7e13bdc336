//! The controller: a GPT-2 transformer with Hugging Face's weight names and shapes
//! (`wte`, `wpe`, `h.N.ln_1`, `h.N.attn.c_attn` stored `[in, out]`, ..., `ln_f`), so a local
//! DistilGPT-2 `model.safetensors` loads unchanged, plus COIN's learned action queries.
//!
//! Input per row: the `L` observation vectors and the prompt's token embeddings (instruction,
//! then the action-space description) in the order [`TokenOrder`] says, then the action
//! queries, with position embeddings `0..T_row`. On the CPU the rows lie end to end, each as
//! long as it is ([`Span::packed`]), so no work goes to padding; elsewhere they are padded at
//! the end, after their queries, where causal attention never looks. Either way a row's output
//! does not depend on the rest of the batch. Output: the vectors at the query positions,
//! `[B, action_tokens, d]`.

use candle_core::{Module, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::config::Gpt2Config;
use crate::error::{ModelError, Result};
use crate::fused::{Gpt2Block, Span, gpt2_block};
use crate::nn::{Dense, LayerNorm};
use crate::perception::Observation;
use crate::pointer::{Pointer, PointerRead};

#[derive(Debug, Clone)]
struct Attention {
    c_attn: Dense,
    c_proj: Dense,
    heads: usize,
}

#[derive(Debug, Clone)]
struct Block {
    ln_1: LayerNorm,
    attn: Attention,
    ln_2: LayerNorm,
    c_fc: Dense,
    mlp_proj: Dense,
}

impl Block {
    fn new(vb: VarBuilder, cfg: &Gpt2Config, zero_residual: bool) -> Result<Block> {
        let d = cfg.n_embd;
        // GPT-2 scales the residual projections by 1/√(2 · layers).
        let std = cfg.initializer_range;
        let proj_std = if zero_residual { 0.0 } else { std / (2.0 * cfg.n_layer as f64).sqrt() };
        Ok(Block {
            ln_1: LayerNorm::new(vb.pp("ln_1"), d, cfg.layer_norm_epsilon)?,
            attn: Attention {
                c_attn: Dense::new(vb.pp("attn").pp("c_attn"), d, 3 * d, std)?,
                c_proj: Dense::new(vb.pp("attn").pp("c_proj"), d, d, proj_std)?,
                heads: cfg.n_head,
            },
            ln_2: LayerNorm::new(vb.pp("ln_2"), d, cfg.layer_norm_epsilon)?,
            c_fc: Dense::new(vb.pp("mlp").pp("c_fc"), d, cfg.inner(), std)?,
            mlp_proj: Dense::new(vb.pp("mlp").pp("c_proj"), cfg.inner(), d, proj_std)?,
        })
    }

    /// The block on `x` `[N, d]` holding the sequences `spans` (padded ones off the CPU); with
    /// `tail`, the output of each sequence's last `tail` positions alone ([`gpt2_block`]).
    fn forward(&self, x: &Tensor, spans: &[Span], tail: Option<usize>) -> candle_core::Result<Tensor> {
        if x.device().is_cpu() {
            let params = [
                &self.ln_1.weight,
                &self.ln_1.bias,
                &self.attn.c_attn.weight,
                &self.attn.c_attn.bias,
                &self.attn.c_proj.weight,
                &self.attn.c_proj.bias,
                &self.ln_2.weight,
                &self.ln_2.bias,
                &self.c_fc.weight,
                &self.c_fc.bias,
                &self.mlp_proj.weight,
                &self.mlp_proj.bias,
            ];
            let shape = Gpt2Block { d: self.ln_1.weight.dim(0)?, inner: self.c_fc.weight.dim(1)?, heads: self.attn.heads, eps: self.ln_1.eps as f32 };
            return gpt2_block(x, &params, shape, spans, tail);
        }
        let (b, t) = (spans.len(), spans.first().map_or(0, |s| s.len));
        let prefix: Vec<usize> = spans.iter().map(|s| s.prefix).collect();
        let z = self.forward_composed(&x.reshape((b, t, ()))?, &prefix)?;
        match tail {
            None => z.reshape(x.shape()),
            Some(q) => z.narrow(1, t - q, q)?.reshape((b * q, ())),
        }
    }

    /// The same block from the single operations (other devices, and the check of the fused one).
    fn forward_composed(&self, x: &Tensor, prefix: &[usize]) -> candle_core::Result<Tensor> {
        let a = self.attention(&self.ln_1.forward(x)?, prefix)?;
        let x = (x + a)?;
        let m = self.mlp_proj.forward(&crate::fused::gelu(&self.c_fc.forward(&self.ln_2.forward(&x)?)?)?)?;
        x + m
    }

    fn attention(&self, x: &Tensor, prefix: &[usize]) -> candle_core::Result<Tensor> {
        let y = crate::fused::prefix_attention(&self.attn.c_attn.forward(x)?, self.attn.heads, prefix)?;
        self.attn.c_proj.forward(&y)
    }
}

/// The prompt tokens of a batch: row `r` has `lens[r]` ids at `ids[r * width..]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Prompts {
    pub ids: Vec<u32>,
    pub lens: Vec<usize>,
    pub width: usize,
}

impl Prompts {
    pub fn new(rows: &[Vec<u32>]) -> Prompts {
        let width = rows.iter().map(|r| r.len()).max().unwrap_or(0).max(1);
        let mut ids = vec![0u32; rows.len() * width];
        for (r, row) in rows.iter().enumerate() {
            ids[r * width..r * width + row.len()].copy_from_slice(row);
        }
        Prompts { ids, lens: rows.iter().map(|r| r.len()).collect(), width }
    }
}

/// Where the observation vectors sit in the controller's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TokenOrder {
    /// `[observation, prompt, queries]`, the paper's: under the causal mask the observation
    /// vectors never see the instruction.
    #[default]
    ObsFirst,
    /// `[prompt, observation, queries]`: every observation vector sees the whole prompt.
    PromptFirst,
}

/// How a fresh controller draws what GPT-2's `initializer_range` does not fix.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ControllerInit {
    /// The action queries' initial standard deviation (`None`: `initializer_range`).
    pub query_std: Option<f64>,
    /// Residual projections at zero, so each block starts as the identity.
    pub zero_residual: bool,
    /// With a [`Pointer`] over the perception module's slots, its read going there.
    pub pointer: Option<PointerRead>,
}

impl ControllerInit {
    pub fn of(model: &crate::config::ModelConfig) -> ControllerInit {
        ControllerInit { query_std: model.action_query_std, zero_residual: model.zero_residual_branches, pointer: model.pointer.then_some(model.pointer_read) }
    }
}

#[derive(Debug, Clone)]
pub struct Controller {
    pub cfg: Gpt2Config,
    pub token_order: TokenOrder,
    /// The observation vectors and the prompt attend to each other in full (a prefix LM's
    /// mask), so the observation sees the whole prompt in either order; the queries stay causal.
    pub prefix_attention: bool,
    /// Position ids by role (`ModelConfig::fixed_positions`).
    pub fixed_positions: bool,
    wte: Tensor,
    wpe: Tensor,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    queries: Tensor,
    obs_tokens: usize,
    /// Reads the perception module's slots from the query positions (`ModelConfig::pointer`).
    pub pointer: Option<Pointer>,
}

impl Controller {
    pub fn new(vb: VarBuilder, cfg: &Gpt2Config, obs_tokens: usize, action_tokens: usize, token_order: TokenOrder, init: ControllerInit) -> Result<Controller> {
        let d = cfg.n_embd;
        let normal = Init::Randn { mean: 0.0, stdev: cfg.initializer_range };
        let blocks = (0..cfg.n_layer).map(|i| Block::new(vb.pp("h").pp(i), cfg, init.zero_residual)).collect::<Result<Vec<_>>>()?;
        Ok(Controller {
            cfg: cfg.clone(),
            token_order,
            prefix_attention: false,
            fixed_positions: false,
            wte: vb.pp("wte").get_with_hints((cfg.vocab_size, d), "weight", normal)?,
            wpe: vb.pp("wpe").get_with_hints((cfg.n_positions, d), "weight", Init::Randn { mean: 0.0, stdev: cfg.initializer_range / 2.0 })?,
            blocks,
            ln_f: LayerNorm::new(vb.pp("ln_f"), d, cfg.layer_norm_epsilon)?,
            queries: vb.pp("action_queries").get_with_hints(
                (action_tokens, d),
                "weight",
                Init::Randn { mean: 0.0, stdev: init.query_std.unwrap_or(cfg.initializer_range) },
            )?,
            obs_tokens,
            pointer: init.pointer.map(|read| Pointer::new(vb.pp("pointer"), d, cfg.initializer_range, read)).transpose()?,
        })
    }

    pub fn action_tokens(&self) -> usize {
        self.queries.dim(0).expect("queries are 2-D")
    }

    /// The token embedding table (the Text and Symbol perception modules start from it).
    pub fn token_embeddings(&self) -> &Tensor {
        &self.wte
    }

    /// Runs the transformer on input embeddings `[B, T, d]` (positions added here) and returns
    /// the final hidden states after `ln_f`; each row's first `prefix[r]` positions attend to
    /// each other in full (empty: GPT-2's causal mask).
    pub fn transform(&self, x: &Tensor, prefix: &[usize]) -> candle_core::Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let positions: Vec<u32> = (0..b).flat_map(|_| 0..t as u32).collect();
        self.transform_at(&x.reshape((b * t, d))?, &Span::padded(b, t, prefix), &positions, None)?.reshape((b, t, d))
    }

    /// The final hidden states `[N, d]` of input embeddings `x` `[N, d]` holding the sequences
    /// `spans`, with each position's position id (`[N]`); with `tail`, those of each sequence's
    /// last `tail` positions alone, `[spans · tail, d]`, where the last block runs on them
    /// alone past attention.
    fn transform_at(&self, x: &Tensor, spans: &[Span], positions: &[u32], tail: Option<usize>) -> candle_core::Result<Tensor> {
        let mut h = self.embed_positions(x, positions)?;
        for (k, b) in self.blocks.iter().enumerate() {
            h = b.forward(&h, spans, tail.filter(|_| k + 1 == self.blocks.len()))?;
        }
        if let (Some(q), true) = (tail, self.blocks.is_empty()) {
            let rows: Vec<u32> = spans.iter().flat_map(|s| (s.start + s.len - q..s.start + s.len).map(|i| i as u32)).collect();
            h = h.index_select(&Tensor::from_vec(rows, spans.len() * q, h.device())?, 0)?;
        }
        self.ln_f.forward(&h)
    }

    /// `x` `[N, d]` plus the position embeddings of `positions` (`[N]`).
    fn embed_positions(&self, x: &Tensor, positions: &[u32]) -> candle_core::Result<Tensor> {
        x + self.wpe.index_select(&Tensor::from_slice(positions, positions.len(), x.device())?, 0)?
    }

    /// GPT-2 on token ids `[B, T]`: the hidden states after `ln_f` (for checking against other
    /// GPT-2 implementations).
    pub fn forward_ids(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        let (b, t) = ids.dims2()?;
        let x = self.wte.index_select(&ids.flatten_all()?, 0)?.reshape((b, t, self.cfg.n_embd))?;
        self.transform(&x, &[])
    }

    /// The action embeddings `[B, action_tokens, d]` of observation vectors `obs` `[B, L, d]`.
    pub fn forward(&self, obs: &Tensor, prompts: &Prompts) -> Result<Tensor> {
        self.forward_with(obs, prompts, 0)
    }

    /// [`Controller::forward`] with `extra` observation vectors past the `obs_tokens`.
    fn forward_with(&self, obs: &Tensor, prompts: &Prompts, extra: usize) -> Result<Tensor> {
        let (b, _, d) = obs.dims3()?;
        let q = self.action_tokens();
        let packed = obs.device().is_cpu();
        let input = self.inputs(obs, prompts, extra, packed)?;
        // Packed, each row ends with its queries: only they go through the last block's MLP.
        if packed {
            return Ok(self.transform_at(&input.x, &input.spans, &input.positions, Some(q))?.reshape((b, q, d))?);
        }
        let hidden = self.transform_at(&input.x, &input.spans, &input.positions, None)?;
        Ok(hidden.index_select(&Tensor::from_vec(input.gather, b * q, obs.device())?, 0)?.reshape((b, q, d))?)
    }

    /// The action embeddings `[B, action_tokens, d]` of what perception sends, and with the
    /// pointer its logits over the slots `[B, S]`: its queries read the slots, which a
    /// controller with a pointer needs and one without refuses.
    pub fn forward_observed(&self, o: &Observation, prompts: &Prompts) -> Result<(Tensor, Option<Tensor>)> {
        let (pointer, (slots, mask)) = match (&self.pointer, &o.slots) {
            (None, None) => return Ok((self.forward(&o.pooled, prompts)?, None)),
            (Some(p), Some(s)) => (p, s),
            (Some(_), None) => {
                return Err(ModelError::Invalid("this controller has a pointer (model.pointer) and reads slots; the observation has none".into()));
            }
            (None, Some(_)) => return Err(ModelError::Invalid("this controller has no pointer (model.pointer) to read the observation's slots".into())),
        };
        let emb = self.forward(&o.pooled, prompts)?;
        let (emb, logits) = match pointer.read() {
            PointerRead::Output => pointer.forward(&emb, slots, mask)?,
            PointerRead::Token => {
                let (token, logits) = pointer.token(&emb, slots, mask)?;
                (self.forward_with(&Tensor::cat(&[&o.pooled, &token], 1)?, prompts, 1)?, logits)
            }
        };
        Ok((emb, Some(logits)))
    }

    /// Each row's positions that attend to each other in full: its observation and prompt, or
    /// none (causal).
    fn prefix(&self, prompts: &Prompts, obs_tokens: usize) -> Vec<usize> {
        match self.prefix_attention {
            true => prompts.lens.iter().map(|n| obs_tokens + n).collect(),
            false => Vec::new(),
        }
    }

    /// The input sequences of observations and prompts, checked: packed end to end, or padded
    /// to the longest.
    fn inputs(&self, obs: &Tensor, prompts: &Prompts, extra: usize, packed: bool) -> Result<Inputs> {
        let (b, l, d) = obs.dims3()?;
        if l != self.obs_tokens + extra || d != self.cfg.n_embd || prompts.lens.len() != b {
            return Err(ModelError::Invalid(format!(
                "the controller takes [{b}, {}, {}] observations for {} prompts, got {:?}",
                self.obs_tokens + extra,
                self.cfg.n_embd,
                prompts.lens.len(),
                obs.dims()
            )));
        }
        let q = self.action_tokens();
        let t = l + prompts.width + q;
        if t > self.cfg.n_positions {
            return Err(ModelError::Invalid(format!("a sequence of {t} tokens is longer than n_positions {}", self.cfg.n_positions)));
        }
        let lens: Vec<usize> = prompts.lens.iter().map(|n| if packed { l + n + q } else { t }).collect();
        let prefix = self.prefix(prompts, l);
        let spans = if packed { Span::packed(&lens, &prefix) } else { Span::padded(b, t, &prefix) };
        let total: usize = lens.iter().sum();
        let dev = obs.device();
        let ids = Tensor::from_slice(&prompts.ids, prompts.ids.len(), dev)?;
        let tokens = self.wte.index_select(&ids, 0)?;
        // One table of every vector a sequence may hold, then each row's positions point into it.
        let pad_row = (b * l + prompts.ids.len() + q) as u32;
        let source = Tensor::cat(&[&obs.reshape((b * l, d))?, &tokens, &self.queries, &Tensor::zeros((1, d), obs.dtype(), dev)?], 0)?;
        let mut index = vec![pad_row; total];
        let mut gather = Vec::with_capacity(b * q);
        let mut positions = vec![0u32; total];
        for (r, s) in spans.iter().enumerate() {
            let row = &mut index[s.start..s.start + s.len];
            let n = prompts.lens[r];
            let (obs_at, prompt_at) = match self.token_order {
                TokenOrder::ObsFirst => (0, l),
                TokenOrder::PromptFirst => (n, 0),
            };
            for k in 0..l {
                row[obs_at + k] = (r * l + k) as u32;
            }
            for k in 0..n {
                row[prompt_at + k] = (b * l + r * prompts.width + k) as u32;
            }
            for k in 0..q {
                row[l + n + k] = (b * l + prompts.ids.len() + k) as u32;
                gather.push((s.start + l + n + k) as u32);
            }
            // GPT-2's 0..T_row, or by role: observation 0..l, queries l..l + q, prompt from l + q.
            let p = &mut positions[s.start..s.start + s.len];
            if self.fixed_positions {
                (0..l).for_each(|k| p[obs_at + k] = k as u32);
                (0..n).for_each(|k| p[prompt_at + k] = (l + q + k) as u32);
                (0..q).for_each(|k| p[l + n + k] = (l + k) as u32);
            } else {
                p.iter_mut().enumerate().for_each(|(k, p)| *p = k as u32);
            }
        }
        let x = source.index_select(&Tensor::from_vec(index, total, dev)?, 0)?;
        Ok(Inputs { x, spans, gather, positions })
    }

    /// What each layer does with a batch: where the action queries look and how widely, and
    /// how many MLP units never open (the diagnostics of seeds that land apart).
    pub fn inspect(&self, obs: &Tensor, prompts: &Prompts) -> Result<Vec<LayerReport>> {
        let input = self.inputs(obs, prompts, 0, false)?;
        let prefix = self.prefix(prompts, self.obs_tokens);
        let (b, l, d) = obs.dims3()?;
        let q = self.action_tokens();
        let t = input.spans.first().map_or(0, |s| s.len);
        let mut h = self.embed_positions(&input.x, &input.positions)?.reshape((b, t, d))?;
        let mut layers = Vec::with_capacity(self.blocks.len());
        for blk in &self.blocks {
            let qkv = blk.attn.c_attn.forward(&blk.ln_1.forward(&h)?)?;
            let heads = blk.attn.heads;
            let p = crate::fused::attention_weights(&qkv, heads, &prefix)?.flatten_all()?.to_vec1::<f32>()?;
            let x1 = (&h + blk.attn.c_proj.forward(&crate::fused::prefix_attention(&qkv, heads, &prefix)?)?)?;
            let u = blk.c_fc.forward(&blk.ln_2.forward(&x1)?)?;
            h = (&x1 + blk.mlp_proj.forward(&crate::fused::gelu(&u)?)?)?;

            let mut report = LayerReport {
                query_entropy: vec![0.0; heads],
                to_observation: vec![0.0; heads],
                to_prompt: vec![0.0; heads],
                to_queries: vec![0.0; heads],
                dead_units: 0.0,
            };
            for r in 0..b {
                let n = prompts.lens[r];
                let obs_at = match self.token_order {
                    TokenOrder::ObsFirst => 0,
                    TokenOrder::PromptFirst => n,
                };
                for hd in 0..heads {
                    for i in l + n..l + n + q {
                        let row = &p[((r * heads + hd) * t + i) * t..][..i + 1];
                        let entropy: f64 = row.iter().filter(|&&w| w > 0.0).map(|&w| -(w as f64) * (w as f64).ln()).sum();
                        report.query_entropy[hd] += entropy / ((i + 1) as f64).ln();
                        let on_obs: f64 = row[obs_at..obs_at + l].iter().map(|&w| w as f64).sum();
                        let on_queries: f64 = row[l + n..].iter().map(|&w| w as f64).sum();
                        report.to_observation[hd] += on_obs;
                        report.to_queries[hd] += on_queries;
                        report.to_prompt[hd] += 1.0 - on_obs - on_queries;
                    }
                }
            }
            let per = (b * q) as f64;
            for v in [&mut report.query_entropy, &mut report.to_observation, &mut report.to_prompt, &mut report.to_queries] {
                v.iter_mut().for_each(|x| *x /= per);
            }
            // A unit is dead when its input is ≤ 0 at every real position of every row.
            let inner = u.dim(2)?;
            let u = u.flatten_all()?.to_vec1::<f32>()?;
            let mut open = vec![false; inner];
            for r in 0..b {
                for i in 0..l + prompts.lens[r] + q {
                    for (o, &v) in open.iter_mut().zip(&u[(r * t + i) * inner..][..inner]) {
                        *o |= v > 0.0;
                    }
                }
            }
            report.dead_units = open.iter().filter(|&&o| !o).count() as f64 / inner as f64;
            layers.push(report);
        }
        Ok(layers)
    }
}

/// The controller's input: the sequences' vectors `x` `[N, d]` and where they lie, the flat
/// indices of the query positions (`[B · action_tokens]`), and each position's position id.
struct Inputs {
    x: Tensor,
    spans: Vec<Span>,
    gather: Vec<u32>,
    positions: Vec<u32>,
}

/// One layer of [`Controller::inspect`]; per-head figures are means over the rows' action
/// queries.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LayerReport {
    /// The entropy of a query's attention over the keys it sees, as a share of the most it
    /// could be (ln of their count): 1 spreads evenly, 0 looks at one key.
    pub query_entropy: Vec<f64>,
    /// The share of a query's attention on the observation vectors, the prompt and the queries.
    pub to_observation: Vec<f64>,
    pub to_prompt: Vec<f64>,
    pub to_queries: Vec<f64>,
    /// The share of MLP units whose input is ≤ 0 at every position of every row: GELU passes
    /// almost nothing there and almost no gradient.
    pub dead_units: f64,
}
