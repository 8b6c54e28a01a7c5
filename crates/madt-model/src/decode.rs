//! Incremental decoding of many episodes at once, with one KV cache per episode: choosing the
//! `N` actions of a step one agent after another costs one token's pass each, not a re-run of
//! the window, and every pass serves all the episodes (the rows) that take it.
//!
//! Per step: [`DtDecoder::begin_step`] (the RTG and STG tokens; returns the step's value),
//! then for each acting position [`DtDecoder::observe`] (an agent's observation; returns its
//! action distribution) and [`DtDecoder::act`] (the action taken; returns its Q and expected
//! cost). When a step would exceed the context `K`, the oldest step leaves the window and the
//! caches are rebuilt from the remaining tokens, so decoding equals the uncached forward on the
//! last `K` steps. The decoder runs on plain copies of the weights ([`DtDecoder::refresh`]
//! after an optimiser step) with the fused kernels' arithmetic.
//!
//! ```
//! use candle_core::{DType, Device};
//! use candle_nn::{VarBuilder, VarMap};
//! use madt_model::{ActionInput, ActionKind, DtConfig, DtTask, decision_transformer};
//! let task = DtTask { n_agents: 2, obs_dim: 3, action: ActionKind::Discrete { n: 4 }, n_safety: 1 };
//! let config = DtConfig { d_model: 16, n_heads: 2, context_len: 3, max_timestep: 10, ..DtConfig::so2_base() };
//! let varmap = VarMap::new();
//! let model = decision_transformer(&config, &task, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
//! let mut decoder = model.decoder(2)?; // two episodes side by side
//! let rows = [0, 1];
//! decoder.pad(&rows, &[0, 1, 1, 0])?; // each row's acting order
//! let values = decoder.begin_step(&rows, &[1.0, 1.0], &[1.0, 1.0], &[0, 0])?.to_vec();
//! assert_eq!(values.len(), 2);
//! let heads = decoder.observe(&rows, &[0, 1], &[0.0; 6])?; // row 0's agent 0, row 1's agent 1
//! assert_eq!(heads.action.len(), 2 * 4); // logits per row
//! let taken = decoder.act(&rows, &[0, 1], ActionInput::Discrete(&[3, 2]))?;
//! assert_eq!(taken.q.len(), 2);
//! # Ok::<(), madt_model::ModelError>(())
//! ```

use candle_nn::Linear;
use rayon::prelude::*;

use crate::config::{ActionKind, AgentMode, DtConfig, DtTask};
use crate::kernels::{self, FlatBlock, LayerCache};
use crate::{DecisionTransformer, ModelError, Result};

/// Tokens per task when the caches are rebuilt after a slide.
const REBUILD_TOKENS: usize = 128;

/// Sequences per task when each takes one new token: a batch's pass through the whole model
/// is long enough to pay for a hand-off to the second core, one product of it is not. The
/// groups depend on the batch alone, so that the rows that share a product never depend on
/// the threads.
const PUSH_SEQS: usize = 4;

/// A group's caches `[layer][sequence]` and attention records, taken out of the decoder for
/// the task that runs the group.
type Group = (Vec<Vec<LayerCache>>, Vec<Vec<f32>>);

/// A linear layer's weight `[out, in]` and bias `[out]`, as plain buffers, the weight also
/// packed for the decoder's products of a few rows.
#[derive(Debug, Clone)]
pub(crate) struct Dense {
    w: Vec<f32>,
    b: Vec<f32>,
    packed: kernels::PackedWeight,
}

impl Dense {
    pub(crate) fn of(l: &Linear) -> Result<Self> {
        let w = l.weight();
        let out = w.dim(0)?;
        let b = match l.bias() {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; out],
        };
        let w = w.flatten_all()?.to_vec1::<f32>()?;
        Ok(Self {
            packed: kernels::PackedWeight::new(&w, out),
            w,
            b,
        })
    }

    /// `y = x W^T + b` over the rows of `x`.
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        self.packed.forward_into(x, &self.b, y);
    }
}

/// Every weight the decoder reads, copied out of the model.
#[derive(Debug, Clone)]
pub(crate) struct Weights {
    pub(crate) rtg: Dense,
    pub(crate) stg: Option<Dense>,
    pub(crate) obs: Dense,
    pub(crate) action_table: Option<Vec<f32>>,
    pub(crate) action_linear: Option<Dense>,
    pub(crate) time: Vec<f32>,
    pub(crate) agent: Vec<f32>,
    pub(crate) embed_ln: [Vec<f32>; 2],
    pub(crate) embed_ln_eps: f32,
    pub(crate) blocks: Vec<FlatBlock>,
    pub(crate) ln_f: [Vec<f32>; 2],
    pub(crate) ln_f_eps: f32,
    pub(crate) action_head: Dense,
    pub(crate) log_std_head: Option<Dense>,
    pub(crate) q_head: Dense,
    pub(crate) value_head: Dense,
    pub(crate) cost_head: Dense,
}

/// The actions one acting position takes, one per row.
#[derive(Debug, Clone, Copy)]
pub enum ActionInput<'a> {
    /// Discrete action indices, `[R]`.
    Discrete(&'a [u32]),
    /// Continuous action vectors, `[R, dim]`.
    Continuous(&'a [f32]),
}

/// The action head's output for the rows of one [`DtDecoder::observe`].
#[derive(Debug, Clone, Copy)]
pub struct ActionHeads<'a> {
    /// `[R, n]` logits (discrete, unmasked) or `[R, dim]` Gaussian means.
    pub action: &'a [f32],
    /// `[R, dim]` bounded log standard deviations (continuous only).
    pub log_std: Option<&'a [f32]>,
}

/// What the model says about the actions of one [`DtDecoder::act`].
#[derive(Debug, Clone, Copy)]
pub struct ActionValues<'a> {
    /// `[R]` Q of each action.
    pub q: &'a [f32],
    /// `[R, S]` expected cost from each action on.
    pub cost: &'a [f32],
}

/// Where one row's episode stands.
#[derive(Debug, Clone, Copy, Default)]
struct Row {
    /// Steps in the window (begun, padding included).
    steps: usize,
    /// The current step's index in the episode.
    timestep: u32,
}

/// Incremental decoder for `batch` episodes side by side (rows), each with its own KV cache:
/// one sequence per row (joint mode) or one per row and agent (independent mode).
#[derive(Debug, Clone)]
pub struct DtDecoder {
    config: DtConfig,
    task: DtTask,
    w: Weights,
    rows: Vec<Row>,
    /// Embedded (and normalised) tokens of each sequence's window, `[tokens, d]`, to rebuild
    /// the caches after a slide.
    tokens: Vec<Vec<f32>>,
    /// `[layer][sequence]`.
    caches: Vec<Vec<LayerCache>>,
    /// Each sequence's newest token's last-layer attention over its window, mean over heads.
    probs: Vec<Vec<f32>>,
    // Reused buffers.
    h: Vec<f32>,
    seqs: Vec<usize>,
    values: Vec<f32>,
    action: Vec<f32>,
    log_std: Vec<f32>,
    q: Vec<f32>,
    cost: Vec<f32>,
}

impl DecisionTransformer {
    /// A decoder for `batch` episodes at once, each at its start (see [`DtDecoder::pad`]).
    pub fn decoder(&self, batch: usize) -> Result<DtDecoder> {
        let per_row = match self.config().agent_mode {
            AgentMode::Joint => 1,
            AgentMode::Independent => self.task().n_agents,
        };
        let seqs = batch * per_row;
        Ok(DtDecoder {
            config: self.config().clone(),
            task: *self.task(),
            w: self.decoder_weights()?,
            rows: vec![Row::default(); batch],
            tokens: vec![Vec::new(); seqs],
            caches: vec![vec![LayerCache::default(); seqs]; self.config().n_layers],
            probs: vec![Vec::new(); seqs],
            h: Vec::new(),
            seqs: Vec::new(),
            values: Vec::new(),
            action: Vec::new(),
            log_std: Vec::new(),
            q: Vec::new(),
            cost: Vec::new(),
        })
    }
}

fn input(name: &'static str, message: String) -> ModelError {
    ModelError::Input { name, message }
}

impl DtDecoder {
    /// Episodes decoded side by side.
    pub fn batch(&self) -> usize {
        self.rows.len()
    }

    /// Agents of the model's task.
    pub fn n_agents(&self) -> usize {
        self.task.n_agents
    }

    /// Takes `model`'s current weights (the same architecture and task). The caches keep what
    /// the old weights computed: call between episodes, then [`reset`](Self::reset) each row.
    pub fn refresh(&mut self, model: &DecisionTransformer) -> Result<()> {
        if model.config() != &self.config || model.task() != &self.task {
            return Err(input(
                "model",
                "refresh() takes a model of the decoder's architecture and task".into(),
            ));
        }
        self.w = model.decoder_weights()?;
        Ok(())
    }

    fn d(&self) -> usize {
        self.config.d_model
    }

    fn seqs_per_row(&self) -> usize {
        match self.config.agent_mode {
            AgentMode::Joint => 1,
            AgentMode::Independent => self.task.n_agents,
        }
    }

    fn per_step(&self) -> usize {
        self.config.tokens_per_step(self.task.n_agents)
    }

    /// The sequences of `row` (one in joint mode, one per agent in independent mode).
    fn row_seqs(&self, row: usize) -> std::ops::Range<usize> {
        let p = self.seqs_per_row();
        row * p..(row + 1) * p
    }

    /// Sequence of `agent`'s tokens in `row`.
    fn seq(&self, row: usize, agent: usize) -> usize {
        match self.config.agent_mode {
            AgentMode::Joint => row,
            AgentMode::Independent => row * self.task.n_agents + agent,
        }
    }

    /// Checks that `rows` are distinct rows of the batch and `lens` (name, given, per row)
    /// fit them.
    fn check_rows(&self, rows: &[usize], lens: &[(&'static str, usize, usize)]) -> Result<()> {
        let mut seen = vec![false; self.rows.len()];
        for &r in rows {
            if r >= seen.len() || std::mem::replace(&mut seen[r], true) {
                return Err(input(
                    "rows",
                    format!("{rows:?}: distinct rows below {} expected", seen.len()),
                ));
            }
        }
        for &(name, given, per_row) in lens {
            if given != rows.len() * per_row {
                return Err(input(
                    name,
                    format!("{given} values for {} rows of {per_row}", rows.len()),
                ));
            }
        }
        Ok(())
    }

    /// The current step of each row and the sequence each row's acting agent (`agents [R]`,
    /// checked) pushes to.
    fn positions(&self, rows: &[usize], agents: &[usize]) -> Result<(Vec<u32>, Vec<usize>)> {
        if let Some(a) = agents.iter().find(|&&a| a >= self.task.n_agents) {
            return Err(input(
                "agent",
                format!("agent {a} of {}", self.task.n_agents),
            ));
        }
        let timesteps = rows.iter().map(|&r| self.rows[r].timestep).collect();
        let seqs = rows
            .iter()
            .zip(agents)
            .map(|(&r, &a)| self.seq(r, a))
            .collect();
        Ok((timesteps, seqs))
    }
    /// The timestep embedding of step `t` (steps past the table share its last row, as in
    /// the uncached forward).
    fn time_of(&self, t: u32) -> &[f32] {
        let d = self.d();
        let t = (t as usize).min(self.config.max_timestep - 1);
        &self.w.time[t * d..(t + 1) * d]
    }

    fn agent_of(&self, agent: usize) -> &[f32] {
        let d = self.d();
        &self.w.agent[agent * d..(agent + 1) * d]
    }

    /// Adds each row's timestep (and agent) embedding to `out [R, d]`.
    fn add_position(&self, out: &mut [f32], timesteps: &[u32], agents: Option<&[usize]>) {
        let d = self.d();
        for (r, row) in out.chunks_exact_mut(d).enumerate() {
            for (x, t) in row.iter_mut().zip(self.time_of(timesteps[r])) {
                *x += t;
            }
            if let Some(agents) = agents {
                for (x, a) in row.iter_mut().zip(self.agent_of(agents[r])) {
                    *x += a;
                }
            }
        }
    }

    /// The RTG tokens `[R, d]` of `rtg [R]` and, with STG, the STG tokens of `stg [R, S]`.
    fn embed_conditioning(
        &self,
        rtg: &[f32],
        stg: &[f32],
        timesteps: &[u32],
    ) -> (Vec<f32>, Option<Vec<f32>>) {
        let d = self.d();
        let mut rtg_tokens = vec![0f32; rtg.len() * d];
        // A linear layer from one input: its weight is a column.
        for (row, &g) in rtg_tokens.chunks_exact_mut(d).zip(rtg) {
            for ((x, w), b) in row.iter_mut().zip(&self.w.rtg.w).zip(&self.w.rtg.b) {
                *x = w * g + b;
            }
        }
        self.add_position(&mut rtg_tokens, timesteps, None);
        let stg_tokens = self.w.stg.as_ref().map(|l| {
            let mut out = vec![0f32; rtg.len() * d];
            l.forward(stg, &mut out);
            self.add_position(&mut out, timesteps, None);
            out
        });
        (rtg_tokens, stg_tokens)
    }

    fn embed_observations(&self, agents: &[usize], obs: &[f32], timesteps: &[u32]) -> Vec<f32> {
        let mut out = vec![0f32; agents.len() * self.d()];
        self.w.obs.forward(obs, &mut out);
        self.add_position(&mut out, timesteps, Some(agents));
        out
    }

    fn embed_actions(
        &self,
        agents: &[usize],
        actions: ActionInput<'_>,
        timesteps: &[u32],
    ) -> Result<Vec<f32>> {
        let d = self.d();
        let r = agents.len();
        let mut out = vec![0f32; r * d];
        match (
            actions,
            self.task.action,
            &self.w.action_table,
            &self.w.action_linear,
        ) {
            (ActionInput::Discrete(a), ActionKind::Discrete { n }, Some(table), _) => {
                if a.len() != r || a.iter().any(|&x| x as usize >= n) {
                    return Err(input(
                        "action",
                        format!("{a:?}: one action below {n} per row expected"),
                    ));
                }
                for (row, &a) in out.chunks_exact_mut(d).zip(a) {
                    row.copy_from_slice(&table[a as usize * d..(a as usize + 1) * d]);
                }
            }
            (ActionInput::Continuous(v), ActionKind::Continuous { dim }, _, Some(l)) => {
                if v.len() != r * dim {
                    return Err(input(
                        "action",
                        format!("{} values for {r} rows of {dim}", v.len()),
                    ));
                }
                l.forward(v, &mut out);
            }
            (a, kind, _, _) => {
                return Err(input("action", format!("{a:?} does not fit {kind:?}")));
            }
        }
        self.add_position(&mut out, timesteps, Some(agents));
        Ok(out)
    }

    /// Runs one raw token per sequence (`x [R, d]`, row `r` for sequence `seqs[r]`) through
    /// the model; leaves the final layer norm's outputs in `self.h`. The sequences run in
    /// groups of [`PUSH_SEQS`], one group per task, each through every layer on its thread.
    fn push(&mut self, seqs: &[usize], x: &[f32]) {
        let d = self.d();
        let Self {
            w,
            tokens,
            caches,
            probs,
            h,
            ..
        } = self;
        let mut cur = vec![0f32; x.len()];
        kernels::layer_norm_into(x, &w.embed_ln[0], &w.embed_ln[1], w.embed_ln_eps, &mut cur);
        for (row, &s) in cur.chunks_exact(d).zip(seqs) {
            tokens[s].extend_from_slice(row);
        }
        let mut groups: Vec<Group> = seqs
            .chunks(PUSH_SEQS)
            .map(|group| {
                let layers = (caches.iter_mut())
                    .map(|l| group.iter().map(|&s| std::mem::take(&mut l[s])).collect())
                    .collect();
                let records = group.iter().map(|&s| std::mem::take(&mut probs[s]));
                (layers, records.collect())
            })
            .collect();
        h.resize(x.len(), 0.0);
        let (blocks, ln_f, ln_f_eps) = (&w.blocks, &w.ln_f, w.ln_f_eps);
        let last = blocks.len().saturating_sub(1);
        groups
            .par_iter_mut()
            .zip(cur.par_chunks(PUSH_SEQS * d))
            .zip(h.par_chunks_mut(PUSH_SEQS * d))
            .for_each(|(((layers, records), cur), h)| {
                kernels::serial(|| {
                    let own: Vec<usize> = (0..records.len()).collect();
                    let mut x = cur.to_vec();
                    let mut y = vec![0f32; x.len()];
                    for (l, (block, layer)) in blocks.iter().zip(layers.iter_mut()).enumerate() {
                        let p = (l == last).then_some(&mut records[..]);
                        block.forward_tokens(&x, layer, &own, p, &mut y);
                        std::mem::swap(&mut x, &mut y);
                    }
                    kernels::layer_norm_into(&x, &ln_f[0], &ln_f[1], ln_f_eps, h);
                })
            });
        for (group, (layers, records)) in seqs.chunks(PUSH_SEQS).zip(groups) {
            for (all, layer) in caches.iter_mut().zip(layers) {
                for (&s, c) in group.iter().zip(layer) {
                    all[s] = c;
                }
            }
            for (&s, r) in group.iter().zip(records) {
                probs[s] = r;
            }
        }
    }

    /// Rebuilds the caches of `seqs` from their tokens (grouped by window length), windows
    /// in groups of about [`REBUILD_TOKENS`] tokens one group per task, each through every
    /// layer on its thread (a window is a few dozen tokens: split layer by layer across the
    /// pool, every pass would cost a fork and a join).
    fn rebuild(&mut self, seqs: &[usize]) {
        let d = self.d();
        let mut lengths: Vec<usize> = seqs.iter().map(|&s| self.tokens[s].len() / d).collect();
        lengths.sort_unstable();
        lengths.dedup();
        for t in lengths {
            let group: Vec<usize> = (seqs.iter().copied())
                .filter(|&s| self.tokens[s].len() / d == t)
                .collect();
            if t == 0 {
                for l in &mut self.caches {
                    for &s in &group {
                        l[s].k.clear();
                        l[s].v.clear();
                    }
                }
                continue;
            }
            // Each sequence's caches `[layer]`, taken out so that the tasks own theirs.
            let mut taken: Vec<Vec<LayerCache>> = group
                .iter()
                .map(|&s| {
                    self.caches
                        .iter_mut()
                        .map(|l| std::mem::take(&mut l[s]))
                        .collect()
                })
                .collect();
            let (tokens, blocks) = (&self.tokens, &self.w.blocks);
            let per_task = (REBUILD_TOKENS / t).max(1);
            taken
                .par_chunks_mut(per_task)
                .zip(group.par_chunks(per_task))
                .for_each(|(caches, seqs)| {
                    kernels::serial(|| {
                        let mut x: Vec<f32> = seqs
                            .iter()
                            .flat_map(|&s| tokens[s].iter().copied())
                            .collect();
                        let mut y = vec![0f32; x.len()];
                        let last = blocks.len().saturating_sub(1);
                        for (l, block) in blocks.iter().enumerate() {
                            let mut layer: Vec<&mut LayerCache> =
                                caches.iter_mut().map(|c| &mut c[l]).collect();
                            if l == last {
                                block.cache_windows(&x, t, &mut layer);
                            } else {
                                block.forward_windows(&x, t, &mut layer, &mut y);
                                std::mem::swap(&mut x, &mut y);
                            }
                        }
                    })
                });
            for (&s, caches) in group.iter().zip(taken) {
                for (layer, c) in self.caches.iter_mut().zip(caches) {
                    layer[s] = c;
                }
            }
        }
    }

    /// Back to the start of an episode in `row` (its buffers keep their memory).
    pub fn reset(&mut self, row: usize) -> Result<()> {
        self.check_rows(&[row], &[])?;
        for s in self.row_seqs(row) {
            self.tokens[s].clear();
            self.probs[s].clear();
            for l in &mut self.caches {
                l[s].k.clear();
                l[s].v.clear();
            }
        }
        self.rows[row] = Row::default();
        Ok(())
    }

    /// Fills the windows of `rows`, fresh episodes, with the `K - 1` padding steps training
    /// puts before an episode's first steps (zero RTG, STG, observations and action 0 or the
    /// zero vector, timestep 0, agents in each row's order: `orders [R, N]`), so that the
    /// first `K - 1` steps are decoded exactly as the training windows that contain them were
    /// seen: the sampler left-pads, and the model's attention does see padded tokens.
    pub fn pad(&mut self, rows: &[usize], orders: &[usize]) -> Result<()> {
        let n = self.task.n_agents;
        self.check_rows(rows, &[("orders", orders.len(), n)])?;
        for (&r, order) in rows.iter().zip(orders.chunks_exact(n)) {
            let mut seen = vec![false; n];
            if order
                .iter()
                .any(|&a| a >= n || std::mem::replace(&mut seen[a], true))
            {
                return Err(input(
                    "orders",
                    format!("{order:?} is not an order of {n} agents"),
                ));
            }
            if self.rows[r].steps != 0 {
                return Err(input(
                    "rows",
                    format!(
                        "row {r} is {} steps in: pad() needs a fresh episode",
                        self.rows[r].steps
                    ),
                ));
            }
        }
        let k = self.config.context_len;
        if k == 1 {
            return Ok(());
        }
        let (d, s) = (self.d(), self.task.n_safety);
        let zero_action = match self.task.action {
            ActionKind::Discrete { .. } => None,
            ActionKind::Continuous { dim } => Some(vec![0f32; n * dim]),
        };
        let discrete = vec![0u32; n];
        let actions = match &zero_action {
            None => ActionInput::Discrete(&discrete),
            Some(v) => ActionInput::Continuous(v),
        };
        let zeros_t = vec![0u32; n];
        let (rtg, stg) = self.embed_conditioning(&[0.0], &vec![0.0; s], &[0]);
        let mut cond = rtg;
        cond.extend(stg.unwrap_or_default());
        let mut all_seqs = Vec::new();
        for (&r, order) in rows.iter().zip(orders.chunks_exact(n)) {
            // The padding step, agents in `order`: the same tokens every padding step.
            let obs = self.embed_observations(order, &vec![0.0; n * self.task.obs_dim], &zeros_t);
            let act = self.embed_actions(order, actions, &zeros_t)?;
            let mut raw: Vec<Vec<f32>> = vec![Vec::new(); self.seqs_per_row()];
            for (pos, &a) in order.iter().enumerate() {
                let step = &mut raw[self.seq(r, a) - self.row_seqs(r).start];
                if step.is_empty() || self.config.agent_mode == AgentMode::Independent {
                    step.extend_from_slice(&cond);
                }
                step.extend_from_slice(&obs[pos * d..(pos + 1) * d]);
                step.extend_from_slice(&act[pos * d..(pos + 1) * d]);
            }
            for (i, step) in raw.iter().enumerate() {
                let mut normed = vec![0f32; step.len()];
                let w = &self.w;
                kernels::layer_norm_into(
                    step,
                    &w.embed_ln[0],
                    &w.embed_ln[1],
                    w.embed_ln_eps,
                    &mut normed,
                );
                let seq = self.row_seqs(r).start + i;
                for _ in 1..k {
                    self.tokens[seq].extend_from_slice(&normed);
                }
                all_seqs.push(seq);
            }
            self.rows[r] = Row {
                steps: k - 1,
                timestep: 0,
            };
        }
        self.rebuild(&all_seqs);
        Ok(())
    }

    /// Starts a step in each of `rows` with its scaled return-to-go (`rtg [R]`), normalised
    /// STG (`stg [R, S]`) and step index; returns each row's value `V(tau_t)` (averaged over
    /// the agents' sequences in independent mode), `[R]`.
    pub fn begin_step(
        &mut self,
        rows: &[usize],
        rtg: &[f32],
        stg: &[f32],
        timesteps: &[u32],
    ) -> Result<&[f32]> {
        let s = self.task.n_safety;
        self.check_rows(
            rows,
            &[
                ("rtg", rtg.len(), 1),
                ("stg", stg.len(), s),
                ("timesteps", timesteps.len(), 1),
            ],
        )?;
        let (d, k, per_row) = (self.d(), self.config.context_len, self.seqs_per_row());
        // Rows whose window is full drop their oldest step.
        let per_step = self.per_step();
        let mut sliding = Vec::new();
        for &r in rows {
            if self.rows[r].steps == k {
                for seq in self.row_seqs(r) {
                    let drop = (per_step * d).min(self.tokens[seq].len());
                    self.tokens[seq].drain(..drop);
                    sliding.push(seq);
                }
                self.rows[r].steps -= 1;
            }
        }
        if !sliding.is_empty() {
            self.rebuild(&sliding);
        }
        for (&r, &t) in rows.iter().zip(timesteps) {
            self.rows[r].steps += 1;
            self.rows[r].timestep = t;
        }
        let (rtg_tokens, stg_tokens) = self.embed_conditioning(rtg, stg, timesteps);
        // Every sequence of a row takes the row's conditioning.
        let mut seqs = std::mem::take(&mut self.seqs);
        seqs.clear();
        seqs.extend(rows.iter().flat_map(|&r| self.row_seqs(r)));
        let spread = |tokens: &[f32]| -> Vec<f32> {
            tokens
                .chunks_exact(d)
                .flat_map(|row| (0..per_row).flat_map(move |_| row.iter().copied()))
                .collect()
        };
        self.push(&seqs, &spread(&rtg_tokens));
        if let Some(stg_tokens) = stg_tokens {
            self.push(&seqs, &spread(&stg_tokens));
        }
        self.seqs = seqs;
        let mut per_seq = vec![0f32; rows.len() * per_row];
        self.w.value_head.forward(&self.h, &mut per_seq);
        self.values.clear();
        self.values.extend(
            per_seq
                .chunks_exact(per_row)
                .map(|v| v.iter().sum::<f32>() / per_row as f32),
        );
        Ok(&self.values)
    }

    /// The APM's credit `alpha_{t-1}` of `row`'s previous step's actions, in the order they
    /// were taken, right after [`begin_step`](Self::begin_step): the last layer's attention of
    /// this step's value query onto each action token, averaged over heads and renormalised
    /// over the agents. `None` in independent mode (no agent sees another), when no step is
    /// in the window before this one (an episode's first step without [`pad`](Self::pad), or
    /// `K = 1`), or for a row out of range. After `pad`, the first step's credit is over the
    /// padding step's actions.
    pub fn credit(&self, row: usize) -> Option<Vec<f32>> {
        if self.config.agent_mode != AgentMode::Joint || self.rows.get(row)?.steps < 2 {
            return None;
        }
        let seq = self.seq(row, 0);
        let probs = &self.probs[seq];
        let cond = self.config.conditioning_tokens();
        // The query is the last token pushed; the previous step starts one step before the
        // current one, which is the last `cond` tokens.
        let prev = (self.tokens[seq].len() / self.d()).checked_sub(cond + self.per_step())?;
        let raw: Vec<f32> = (0..self.task.n_agents)
            .map(|k| probs.get(prev + cond + 2 * k + 1).copied())
            .collect::<Option<_>>()?;
        let total: f32 = raw.iter().sum::<f32>() + 1e-12;
        Some(raw.iter().map(|r| r / total).collect())
    }

    /// Each row's acting agent (`agents [R]`) observes `obs [R, obs_dim]`; returns the rows'
    /// action distributions.
    pub fn observe(
        &mut self,
        rows: &[usize],
        agents: &[usize],
        obs: &[f32],
    ) -> Result<ActionHeads<'_>> {
        self.check_rows(
            rows,
            &[
                ("agents", agents.len(), 1),
                ("obs", obs.len(), self.task.obs_dim),
            ],
        )?;
        let (timesteps, seqs) = self.positions(rows, agents)?;
        let x = self.embed_observations(agents, obs, &timesteps);
        self.push(&seqs, &x);
        let out = self.w.action_head.b.len();
        self.action.resize(rows.len() * out, 0.0);
        self.w.action_head.forward(&self.h, &mut self.action);
        let log_std = match &self.w.log_std_head {
            Some(head) => {
                self.log_std.resize(rows.len() * out, 0.0);
                head.forward(&self.h, &mut self.log_std);
                // tanh into [log_std_min, log_std_max] (ODT's bounded log-std).
                let (lo, hi) = (self.config.log_std_min, self.config.log_std_max);
                for x in &mut self.log_std {
                    *x = (x.tanh() + 1.0) * (0.5 * (hi - lo)) + lo;
                }
                Some(&self.log_std[..])
            }
            None => None,
        };
        Ok(ActionHeads {
            action: &self.action,
            log_std,
        })
    }

    /// Each row's acting agent (`agents [R]`) takes its action; returns the actions' Q and
    /// expected cost.
    pub fn act(
        &mut self,
        rows: &[usize],
        agents: &[usize],
        actions: ActionInput<'_>,
    ) -> Result<ActionValues<'_>> {
        self.check_rows(rows, &[("agents", agents.len(), 1)])?;
        let (timesteps, seqs) = self.positions(rows, agents)?;
        let x = self.embed_actions(agents, actions, &timesteps)?;
        self.push(&seqs, &x);
        self.q.resize(rows.len(), 0.0);
        self.w.q_head.forward(&self.h, &mut self.q);
        self.cost.resize(rows.len() * self.task.n_safety, 0.0);
        self.w.cost_head.forward(&self.h, &mut self.cost);
        Ok(ActionValues {
            q: &self.q,
            cost: &self.cost,
        })
    }
}
