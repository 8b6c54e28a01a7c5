//! [`WindowSampler`]: batches of `K`-step windows for sequence models, with return-to-go and
//! Safety-To-Go per step, never crossing episode boundaries, left-padded with a mask.
//!
//! A window ends at some step `t` of an episode and holds steps `t-K+1 ..= t`; at the start of
//! an episode the missing steps are padding (mask 0, zeros). Every window also carries the
//! conditioning of step `t+1` (`next_rtg`, `next_stg`), since the APM reads the value query of
//! the step after each one. STG comes from `madt_safety::relabel`, the same tracker online
//! rollouts use.

use madt_envs::seed::SplitMix64;
use madt_safety::{SafetySpec, relabel};
use serde::{Deserialize, Serialize};

use crate::{DataError, Dataset, Result};

/// How episodes are drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Weighting {
    /// Every step equally likely as a window end (episodes in proportion to their length).
    #[default]
    Uniform,
    /// Episodes in proportion to `(R - R_min) / (R_max - R_min) + floor`, times their length.
    Return {
        /// Weight of the worst episode relative to the best (keeps it in the data).
        floor: f64,
    },
    /// CDT's cost weighting: episodes in proportion to `sum_s max(0, V_s - C_s) / V_s + floor`
    /// (safer episodes more often), times their length.
    Budget {
        /// Weight of an episode over every budget.
        floor: f64,
    },
}

/// Sampler settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerConfig {
    /// Steps per window `K`.
    pub context_len: usize,
    /// Windows per batch `B`.
    pub batch_size: usize,
    /// Return-to-go is multiplied by this (DT divides returns by a scale).
    pub rtg_scale: f32,
    /// How episodes are drawn by [`WindowSampler::sample`].
    pub weighting: Weighting,
    /// CDT's Pareto-frontier return/cost relabelling, off by default.
    pub relabel: Option<ParetoRelabel>,
    /// What each episode's STG counts down from.
    pub budget_labels: BudgetLabels,
}

/// The budget an episode's STG labels count down from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BudgetLabels {
    /// The spec's limits `V`: `STG_t / V = 1 - v_{t-1} / V`, the same first token for every
    /// episode.
    #[default]
    Fixed,
    /// Hindsight (CDT's cost-to-go): each episode counts down from its own episode cost `C`,
    /// `(C - v_{t-1}) / V`, so the first token says how much cost the episode incurs and
    /// asking with a budget `V'` asks for an episode of cost about `V'`. Normalised by the
    /// spec's `V` so that tokens of different episodes are comparable.
    Hindsight,
}

/// CDT's augmentation (Liu et al., 2023), with the episode cost measured as
/// `C = sum_s C_s / V_s`: for a fraction of the dataset's size, draw a cost target `c` in
/// `[C_min, C_max]` and a return target above the best return any episode reaches within `c`
/// (so deliberately unattainable); link it to that best episode within `c` and relabel a copy
/// of it: its return-to-go shifted to start at the target, its budgets scaled to `c / C`.
/// Asked for an impossible return under a budget, the model learns to copy the best safe
/// behaviour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParetoRelabel {
    /// Relabelled copies per real episode (CDT's `augment_percent`, 0.2).
    pub fraction: f64,
    /// How far above the best return targets may go, as a fraction of the return range.
    pub return_margin: f64,
    /// Seed of the targets.
    pub seed: u64,
}

impl Default for ParetoRelabel {
    fn default() -> Self {
        Self {
            fraction: 0.2,
            return_margin: 0.25,
            seed: 0,
        }
    }
}

/// One relabelled copy of an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relabelled {
    /// The real episode it copies.
    pub base: usize,
    /// The return its return-to-go now starts from.
    pub target_return: f64,
    /// Its budgets are the spec's times this (`c / C_base`, or 1 for a cost-free episode).
    pub budget_scale: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            context_len: 10,
            batch_size: 64,
            rtg_scale: 1.0,
            weighting: Weighting::Uniform,
            relabel: None,
            budget_labels: BudgetLabels::Fixed,
        }
    }
}

/// One batch, flat row-major arrays reused between calls.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// `B`.
    pub batch_size: usize,
    /// `K`.
    pub context_len: usize,
    /// `[B, K, N, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[B, K, state_dim]`.
    pub state: Vec<f32>,
    /// `[B, K, N]` (discrete).
    pub actions: Vec<u32>,
    /// `[B, K, action_dim]` (continuous).
    pub actions_f32: Vec<f32>,
    /// `[B, K, N, n_actions]` (discrete).
    pub avail: Vec<u8>,
    /// `[B, K]` rewards.
    pub reward: Vec<f32>,
    /// `[B, K]` scaled return-to-go `sum_{k>=t} r_k`.
    pub rtg: Vec<f32>,
    /// `[B, K, S]` normalised Safety-To-Go `STG_t / V`.
    pub stg: Vec<f32>,
    /// `[B, K, S]` cost accumulated before the step, `v_{t-1} = V - STG_t`.
    pub prior_cost: Vec<f32>,
    /// `[B, K, S]` violations of the step.
    pub violations: Vec<f32>,
    /// `[B, K, S]` cost-to-go `sum_{k>=t} c_k` (cost-head target).
    pub cost_to_go: Vec<f32>,
    /// `[B, K]` step index in the episode.
    pub timesteps: Vec<u32>,
    /// `[B, K]` 1 for real steps, 0 for padding.
    pub mask: Vec<f32>,
    /// `[B]` scaled return-to-go of the step after the window (0 after the last step).
    pub next_rtg: Vec<f32>,
    /// `[B, S]` normalised STG of the step after the window.
    pub next_stg: Vec<f32>,
}

/// Draws windows from a [`Dataset`] (and, with [`ParetoRelabel`], from relabelled copies of
/// its episodes).
#[derive(Debug, Clone)]
pub struct WindowSampler<'a> {
    data: &'a Dataset,
    config: SamplerConfig,
    kinds: usize,
    labels: Labels,
    relabelled: Vec<Relabelled>,
    /// Cumulative episode weights for weighted draws.
    cumulative: Vec<f64>,
}

/// Where an episode's labels lie, and where its data lies in the dataset's columns.
#[derive(Debug, Clone, Copy)]
struct LabelEpisode {
    start: usize,
    len: usize,
    data_start: usize,
}

impl<'a> WindowSampler<'a> {
    /// A sampler over `data` with budgets `spec` (its kinds must be the dataset's).
    pub fn new(data: &'a Dataset, spec: &SafetySpec, config: SamplerConfig) -> Result<Self> {
        if config.context_len == 0 || config.batch_size == 0 {
            return Err(DataError::InvalidConfig(
                "context_len and batch_size must be > 0".into(),
            ));
        }
        if !config.rtg_scale.is_finite() {
            return Err(DataError::InvalidConfig("rtg_scale must be finite".into()));
        }
        let names: Vec<&str> = spec.names().collect();
        if names
            != data
                .manifest()
                .env_spec
                .safety_kinds
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>()
        {
            return Err(DataError::InvalidConfig(format!(
                "budget kinds {names:?} differ from the dataset's {:?}",
                data.manifest().env_spec.safety_kinds
            )));
        }
        let s = spec.len();
        let mut labels = Labels::default();
        let (mut returns, mut safety, mut costs) = (Vec::new(), Vec::new(), Vec::new());
        for r in data.episode_ranges() {
            let stats = labels.push(data, spec, spec, r.start, r.len, 0.0, &config)?;
            returns.push(stats.0);
            costs.push(stats.1);
            safety.push(stats.2);
        }
        let relabelled = match &config.relabel {
            Some(p) => pareto_targets(p, &returns, &costs, data.len())?,
            None => Vec::new(),
        };
        for r in &relabelled {
            let base = data.episode_ranges()[r.base];
            let scaled = SafetySpec::new(
                spec.names().map(str::to_owned).zip(
                    spec.limits()
                        .iter()
                        .map(|v| (f64::from(*v) * r.budget_scale) as f32),
                ),
            )?;
            let stats = labels.push(
                data,
                &scaled,
                spec,
                base.start,
                base.len,
                r.target_return - returns[r.base],
                &config,
            )?;
            returns.push(stats.0);
            safety.push(stats.2);
        }
        let mut weights: Vec<f64> = labels.episodes.iter().map(|e| e.len as f64).collect();
        match config.weighting {
            Weighting::Uniform => {}
            Weighting::Return { floor } | Weighting::Budget { floor }
                if !(floor.is_finite() && floor >= 0.0) =>
            {
                return Err(DataError::InvalidConfig(
                    "weighting floor must be finite and >= 0".into(),
                ));
            }
            Weighting::Return { floor } => {
                let (lo, hi) = returns
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), r| {
                        (l.min(*r), h.max(*r))
                    });
                for (w, r) in weights.iter_mut().zip(&returns) {
                    *w *= if hi > lo { (r - lo) / (hi - lo) } else { 1.0 } + floor;
                }
            }
            Weighting::Budget { floor } => {
                for (w, f) in weights.iter_mut().zip(&safety) {
                    *w *= f + floor;
                }
            }
        }
        let mut cumulative = Vec::with_capacity(weights.len());
        let mut total = 0.0;
        for w in weights {
            total += w;
            cumulative.push(total);
        }
        if total.is_nan() || total <= 0.0 {
            return Err(DataError::InvalidConfig(
                "every episode has weight 0 under this weighting (raise floor)".into(),
            ));
        }
        Ok(Self {
            data,
            config,
            kinds: s,
            labels,
            relabelled,
            cumulative,
        })
    }

    /// The relabelled copies (empty without [`ParetoRelabel`]).
    pub fn relabelled(&self) -> &[Relabelled] {
        &self.relabelled
    }

    /// The settings.
    pub fn config(&self) -> &SamplerConfig {
        &self.config
    }

    /// Number of distinct windows: one per step of the dataset and of its relabelled copies.
    pub fn windows(&self) -> usize {
        self.labels.rtg.len()
    }

    /// A random batch of windows drawn with replacement under the configured weighting.
    pub fn sample(&self, rng: &mut SplitMix64, batch: &mut Batch) {
        let ranges = self.data.episode_ranges();
        let total = *self.cumulative.last().expect("a dataset has an episode");
        self.prepare(batch);
        for slot in 0..self.config.batch_size {
            let u = f64::from(rng.next_f32()) * total;
            let e = self
                .cumulative
                .partition_point(|c| *c <= u)
                .min(ranges.len() - 1);
            let r = ranges[e];
            self.fill_window(slot, r.start + rng.below(r.len), batch);
        }
    }

    /// Every window once, in an order shuffled by `(seed, epoch)`: window ends, chunk them
    /// by `batch_size` and pass each chunk to [`fill`](Self::fill).
    pub fn epoch(&self, seed: u64, epoch: u64) -> Vec<u32> {
        let mut order: Vec<u32> = (0..self.windows() as u32).collect();
        let mut rng = SplitMix64::new(madt_envs::seed::derive_seed(seed, 0x5A3B, epoch));
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i + 1));
        }
        order
    }

    /// Fills `batch` with the windows ending at label steps `ends` (values below
    /// [`windows`](Self::windows); at most `batch_size`; missing rows are all padding).
    ///
    /// # Panics
    /// If an end is not below `windows()`.
    pub fn fill(&self, ends: &[u32], batch: &mut Batch) {
        self.prepare(batch);
        for (slot, &end) in ends.iter().take(self.config.batch_size).enumerate() {
            self.fill_window(slot, end as usize, batch);
        }
    }

    /// Sizes and zeroes the batch arrays (no allocation once sized).
    fn prepare(&self, batch: &mut Batch) {
        let d = self.data.dims();
        let (b, k, s) = (self.config.batch_size, self.config.context_len, self.kinds);
        let resize_f = |v: &mut Vec<f32>, n: usize| {
            v.clear();
            v.resize(n, 0.0);
        };
        batch.batch_size = b;
        batch.context_len = k;
        resize_f(&mut batch.obs, b * k * d.n_agents * d.obs_dim);
        resize_f(&mut batch.state, b * k * d.state_dim);
        batch.actions.clear();
        batch.avail.clear();
        if d.discrete {
            batch.actions.resize(b * k * d.n_agents, 0);
            batch.avail.resize(b * k * d.n_agents * d.action_dim, 0);
            batch.actions_f32.clear();
        } else {
            resize_f(&mut batch.actions_f32, b * k * d.action_dim);
        }
        for v in [&mut batch.reward, &mut batch.rtg, &mut batch.mask] {
            resize_f(v, b * k);
        }
        for v in [
            &mut batch.stg,
            &mut batch.prior_cost,
            &mut batch.violations,
            &mut batch.cost_to_go,
        ] {
            resize_f(v, b * k * s);
        }
        batch.timesteps.clear();
        batch.timesteps.resize(b * k, 0);
        resize_f(&mut batch.next_rtg, b);
        resize_f(&mut batch.next_stg, b * s);
    }

    fn fill_window(&self, slot: usize, end: usize, batch: &mut Batch) {
        let d = self.data.dims();
        let c = self.data.columns();
        let (k, s) = (self.config.context_len, self.kinds);
        let e = self.labels.step_episode[end] as usize;
        let r = self.labels.episodes[e];
        // `first` and `end` index labels; `src` the same steps in the dataset's columns.
        let first = end.saturating_sub(k - 1).max(r.start);
        let src = r.data_start + (first - r.start);
        let pad = k - (end + 1 - first);
        let row = slot * k + pad;
        let n = end + 1 - first;
        let copy = |dst: &mut [f32], from: &[f32], at: usize, w: usize| {
            dst[row * w..(row + n) * w].copy_from_slice(&from[at * w..(at + n) * w]);
        };
        copy(&mut batch.obs, &c.obs, src, d.n_agents * d.obs_dim);
        copy(&mut batch.state, &c.state, src, d.state_dim);
        if d.discrete {
            let na = d.n_agents;
            batch.actions[row * na..(row + n) * na]
                .copy_from_slice(&c.actions_u32[src * na..(src + n) * na]);
            let w = na * d.action_dim;
            batch.avail[row * w..(row + n) * w].copy_from_slice(&c.avail[src * w..(src + n) * w]);
        } else {
            copy(&mut batch.actions_f32, &c.actions_f32, src, d.action_dim);
        }
        copy(&mut batch.reward, &c.reward, src, 1);
        copy(&mut batch.violations, &c.violations, src, s);
        copy(&mut batch.rtg, &self.labels.rtg, first, 1);
        copy(&mut batch.stg, &self.labels.stg, first, s);
        copy(&mut batch.prior_cost, &self.labels.prior, first, s);
        copy(&mut batch.cost_to_go, &self.labels.ctg, first, s);
        for i in 0..n {
            batch.timesteps[row + i] = (first - r.start + i) as u32;
            batch.mask[row + i] = 1.0;
        }
        let last = end + 1 == r.start + r.len;
        batch.next_rtg[slot] = if last { 0.0 } else { self.labels.rtg[end + 1] };
        let next = if last {
            &self.labels.final_stg[e * s..(e + 1) * s]
        } else {
            &self.labels.stg[(end + 1) * s..(end + 2) * s]
        };
        batch.next_stg[slot * s..(slot + 1) * s].copy_from_slice(next);
    }
}

/// The labels windows are cut from: per label step the scaled RTG, normalised STG `[T, S]`,
/// prior cost `[T, S]` and cost-to-go `[T, S]`; per episode the STG after its last step
/// `[E, S]`; the episode of every label step; and the episodes (the real ones, then any
/// relabelled copies).
#[derive(Debug, Clone, Default)]
struct Labels {
    rtg: Vec<f32>,
    stg: Vec<f32>,
    prior: Vec<f32>,
    ctg: Vec<f32>,
    final_stg: Vec<f32>,
    step_episode: Vec<u32>,
    episodes: Vec<LabelEpisode>,
}

impl Labels {
    /// Labels the dataset's steps `start .. start + len` under `spec` (the reference spec's
    /// limits, scaled for a relabelled copy), with the return-to-go shifted by `rtg_shift`;
    /// returns (return, cost `sum_s C_s / V_s`, safety margin `sum_s max(0, V_s - C_s) / V_s`),
    /// all unshifted and under `spec`.
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        data: &Dataset,
        spec: &SafetySpec,
        reference: &SafetySpec,
        start: usize,
        len: usize,
        rtg_shift: f64,
        config: &SamplerConfig,
    ) -> Result<(f64, f64, f64)> {
        let c = data.columns();
        let s = spec.len();
        let e = self.episodes.len();
        let label_start = self.rtg.len();
        let violations = &c.violations[start * s..(start + len) * s];
        let labels = relabel(spec, violations)?;
        let prior_start = self.prior.len();
        self.prior.extend(
            labels
                .stg()
                .iter()
                .enumerate()
                .map(|(k, st)| spec.limits()[k % s] - st),
        );
        match config.budget_labels {
            BudgetLabels::Fixed => self.stg.extend(labels.normalised(spec)),
            BudgetLabels::Hindsight => {
                // The copy's budget is its own cost, scaled as the spec was.
                let budget: Vec<f64> = (0..s)
                    .map(|k| {
                        labels.episode_cost()[k] * f64::from(spec.limits()[k])
                            / f64::from(reference.limits()[k])
                    })
                    .collect();
                let prior = &self.prior[prior_start..];
                let stg: Vec<f32> = prior
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        let k = i % s;
                        ((budget[k] - f64::from(*p)) / f64::from(reference.limits()[k])) as f32
                    })
                    .collect();
                self.stg.extend(stg);
            }
        }
        let rtg_scale = config.rtg_scale;
        let (mut rtg, mut ctg) = (vec![0f32; len], vec![0f32; len * s]);
        let mut acc = 0.0f64;
        let mut acc_c = vec![0.0f64; s];
        for t in (0..len).rev() {
            acc += f64::from(c.reward[start + t]);
            rtg[t] = ((acc + rtg_shift) as f32) * rtg_scale;
            for k in 0..s {
                acc_c[k] += f64::from(violations[t * s + k]);
                ctg[t * s + k] = acc_c[k] as f32;
            }
        }
        self.rtg.extend(rtg);
        self.ctg.extend(ctg);
        let mut cost = 0.0;
        let mut margin = 0.0;
        for (k, (total, v)) in labels.episode_cost().iter().zip(spec.limits()).enumerate() {
            let v = f64::from(*v);
            self.final_stg.push(match config.budget_labels {
                BudgetLabels::Fixed => ((v - total) / v) as f32,
                // Every hindsight budget is spent exactly by the end of its episode.
                BudgetLabels::Hindsight => {
                    let scaled = total * v / f64::from(reference.limits()[k]);
                    ((scaled - total) / f64::from(reference.limits()[k])) as f32
                }
            });
            cost += total / v;
            margin += (v - total).max(0.0) / v;
        }
        self.step_episode.extend(std::iter::repeat_n(e as u32, len));
        self.episodes.push(LabelEpisode {
            start: label_start,
            len,
            data_start: start,
        });
        Ok((acc, cost, margin))
    }
}

/// CDT's targets: for `fraction * n` copies, a cost target `c`, the best episode within it
/// and a return target above that episode's return.
fn pareto_targets(
    p: &ParetoRelabel,
    returns: &[f64],
    costs: &[f64],
    n: usize,
) -> Result<Vec<Relabelled>> {
    if !(p.fraction.is_finite()
        && p.fraction >= 0.0
        && p.return_margin.is_finite()
        && p.return_margin >= 0.0)
    {
        return Err(DataError::InvalidConfig(
            "relabel fraction and return_margin must be finite and >= 0".into(),
        ));
    }
    let (c_lo, c_hi) = costs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), c| {
            (l.min(*c), h.max(*c))
        });
    let (r_lo, r_hi) = returns
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), r| {
            (l.min(*r), h.max(*r))
        });
    let top = r_hi + p.return_margin * (r_hi - r_lo).max(1e-6);
    let mut rng = SplitMix64::new(p.seed);
    let count = (p.fraction * n as f64).round() as usize;
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        let c = c_lo + f64::from(rng.next_f32()) * (c_hi - c_lo);
        // The best return within cost c (the frontier at c) and the episode that reaches it.
        let base = (0..returns.len())
            .filter(|&e| costs[e] <= c)
            .max_by(|&a, &b| returns[a].total_cmp(&returns[b]).then(b.cmp(&a)))
            .expect("the cheapest episode is always within c");
        let target_return = returns[base] + f64::from(rng.next_f32()) * (top - returns[base]);
        let budget_scale = if costs[base] > 0.0 {
            (c / costs[base]).max(1.0)
        } else {
            1.0
        };
        out.push(Relabelled {
            base,
            target_return,
            budget_scale,
        });
    }
    Ok(out)
}
