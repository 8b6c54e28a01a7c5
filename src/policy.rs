//! The one acting loop of the Decision Transformer: [`DtActor`] plays a batch of episodes
//! side by side (one batched decoder pass per token for all of them), with the STG counted
//! down from the observed violations every step and the agents in the order of the one
//! [`OrderRule`]. Fine-tuning's rollouts, evaluation, collection (`collect --policy
//! checkpoint:DIR`, through [`CheckpointPolicy`]) and the constraint's greedy episodes all act
//! through it, so the policy that is measured is the policy that is trained.

use std::path::Path;

use anyhow::{Context, bail};
use candle_core::Device;
use madt_credit::{AgentOrder, ContributionTracker};
use madt_data::{ActionsMut, BehaviourPolicy};
use madt_envs::seed::SplitMix64;
use madt_envs::{EnvSpec, MultiAgentEnv, StepBuffers, VecEnv};
use madt_model::{
    ActionInput, ActionKind, DecisionTransformer, DtDecoder, DtTask, load_checkpoint,
};
use madt_ppo::{ActionMode, categorical, gaussian};
use madt_safety::{SafetySpec, Stg};
use serde::{Deserialize, Serialize};

/// Name of the conditioning file in a checkpoint directory.
pub const CONDITIONING: &str = "conditioning.json";

/// How a checkpoint is conditioned when it acts: the return it is asked for and the safety
/// budget its STG counts down from. Training writes it beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Conditioning {
    /// Return-to-go at the start of an episode (unscaled).
    pub target_return: f32,
    /// The scale the model's RTG tokens were trained with.
    pub rtg_scale: f32,
    /// Budget per safety kind `(name, V)`, in the env's safety-kind order: the STG counts
    /// down from these.
    pub budgets: Vec<(String, f32)>,
    /// The STG token is `STG_t / stg_scale` per kind: the reference limits the model was
    /// trained with (equal to the budgets unless asking for another budget).
    pub stg_scale: Vec<f32>,
    /// Order the agents act in by their running APM contributions (as trained), or by id.
    pub apm_order: bool,
    /// Sample actions (true) or take the most likely (false).
    pub sample: bool,
}

impl Conditioning {
    /// Reads `dir/conditioning.json`.
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(CONDITIONING);
        let text = std::fs::read(&path).with_context(|| {
            format!(
                "{}: a checkpoint policy needs its conditioning",
                path.display()
            )
        })?;
        let c: Self =
            serde_json::from_slice(&text).with_context(|| format!("{}", path.display()))?;
        anyhow::ensure!(
            c.stg_scale.len() == c.budgets.len()
                && c.stg_scale.iter().all(|v| v.is_finite() && *v > 0.0)
                && c.target_return.is_finite()
                && c.rtg_scale.is_finite(),
            "{}: stg_scale needs one finite value > 0 per budget, and finite returns",
            path.display()
        );
        Ok(c)
    }

    /// The same conditioning with other budgets (`(name, V)`, names as the env's).
    pub fn with_budgets(&self, budgets: Vec<(String, f32)>) -> anyhow::Result<Self> {
        let names = |b: &[(String, f32)]| b.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
        anyhow::ensure!(
            names(&budgets) == names(&self.budgets),
            "budgets {:?} must name the kinds {:?} in order",
            names(&budgets),
            names(&self.budgets)
        );
        Ok(Self {
            budgets,
            ..self.clone()
        })
    }

    /// The same conditioning with what a caller asks for instead: a return target, budgets
    /// for some kinds (the others keep theirs; a name that is no kind is an error), sampling
    /// or the most likely action. `None` keeps the checkpoint's.
    pub fn overridden(
        mut self,
        target_return: Option<f32>,
        budgets: Option<&[(String, f32)]>,
        sample: Option<bool>,
    ) -> anyhow::Result<Self> {
        if let Some(r) = target_return {
            anyhow::ensure!(r.is_finite(), "a target return must be finite, got {r}");
            self.target_return = r;
        }
        if let Some(b) = budgets {
            for (name, _) in b {
                anyhow::ensure!(
                    self.budgets.iter().any(|(n, _)| n == name),
                    "budget {name}: not a safety kind of this checkpoint ({:?})",
                    self.budgets.iter().map(|(n, _)| n).collect::<Vec<_>>()
                );
            }
            let merged = (self.budgets.iter())
                .map(|(name, v)| {
                    let v = b.iter().find(|(n, _)| n == name).map_or(*v, |(_, v)| *v);
                    (name.clone(), v)
                })
                .collect();
            self = self.with_budgets(merged)?;
        }
        if let Some(s) = sample {
            self.sample = s;
        }
        Ok(self)
    }
}

/// The task sizes a model for `spec` must have.
pub fn task_of(spec: &EnvSpec) -> anyhow::Result<DtTask> {
    let action = match spec.n_actions() {
        Some(n) => ActionKind::Discrete { n },
        None => {
            let dims = spec.action_dims();
            anyhow::ensure!(
                dims.iter().all(|d| *d == dims[0]),
                "agents with different action sizes need padding, not supported yet"
            );
            ActionKind::Continuous { dim: dims[0] }
        }
    };
    Ok(DtTask {
        n_agents: spec.n_agents(),
        obs_dim: spec.obs_dim(),
        action,
        n_safety: spec.n_safety(),
    })
}

/// How the agents' acting order is chosen: one rule for every episode a DT plays.
///
/// An episode's order is fixed when it starts: the model sees one order per window (the
/// token layout holds the agents in one order, `DtInput::agent_ids`), so an order that
/// changed within an episode would show the model windows it was never trained on, and the
/// PPO update could not recompute the probabilities the actions were taken with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OrderRule {
    /// Agents by id.
    ById,
    /// Agents by descending running APM contribution `c^n = sum_t alpha_t^n (Q_t^n - V_t)`,
    /// summed over every step this actor has played so far (all its episodes and rows, in
    /// row order each step), as it stands when the episode starts.
    ByContribution,
}

impl OrderRule {
    /// The rule a checkpoint was trained for: by contribution with the APM order.
    pub fn of(conditioning: &Conditioning) -> Self {
        if conditioning.apm_order {
            OrderRule::ByContribution
        } else {
            OrderRule::ById
        }
    }
}

/// One row's episode as the actor sees it.
#[derive(Debug, Clone)]
struct ActorRow {
    stg: Stg,
    rtg: f32,
    t: u32,
    order: Vec<usize>,
    /// Q of each agent's last action (by agent id) and the value of its step.
    last_q: Vec<f32>,
    last_value: f32,
    rng: SplitMix64,
}

/// What one [`DtActor::act`] chose and saw, rows in the order they were given.
#[derive(Debug, Clone, Default)]
pub struct ActStep {
    /// `[R, N]` discrete actions by agent id (empty for continuous).
    pub actions: Vec<u32>,
    /// `[R, N * dim]` continuous actions by agent id, clamped to `[-1, 1]` (empty for discrete).
    pub continuous: Vec<f32>,
    /// `[R, N * dim]` the continuous actions as drawn, before the clamp: the ones `log_probs`
    /// scores (empty for discrete).
    pub sampled: Vec<f32>,
    /// `[R, N]` log-probability of each agent's action under the policy it was drawn from
    /// (continuous: of the action before the clamp), by agent id.
    pub log_probs: Vec<f32>,
    /// `[R]` the model's value of the step.
    pub values: Vec<f32>,
    /// `[R]` the scaled return-to-go the step was conditioned on.
    pub rtg: Vec<f32>,
    /// `[R, S]` the normalised STG the step was conditioned on.
    pub stg: Vec<f32>,
}

/// A Decision Transformer playing `batch` episodes side by side.
pub struct DtActor {
    decoder: DtDecoder,
    conditioning: Conditioning,
    task: DtTask,
    rule: OrderRule,
    mode: ActionMode,
    /// `ln` of the factor on the Gaussian head's standard deviation (0: as trained).
    log_std_shift: f32,
    tracker: ContributionTracker,
    rows: Vec<ActorRow>,
    step: ActStep,
}

impl DtActor {
    /// An actor for `batch` episodes of `model` conditioned by `conditioning` (its budgets in
    /// the env's safety-kind order), sampling or greedy as `conditioning.sample` says; row
    /// `i` draws from its own stream of `seed`.
    pub fn new(
        model: &DecisionTransformer,
        conditioning: Conditioning,
        batch: usize,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let budget = SafetySpec::new(conditioning.budgets.iter().cloned())?;
        let task = *model.task();
        anyhow::ensure!(
            budget.len() == task.n_safety,
            "{} budgets for a model of {} safety kinds",
            budget.len(),
            task.n_safety
        );
        let n = task.n_agents;
        Ok(Self {
            decoder: model.decoder(batch)?,
            rule: OrderRule::of(&conditioning),
            mode: if conditioning.sample {
                ActionMode::Sample
            } else {
                ActionMode::Greedy
            },
            log_std_shift: 0.0,
            tracker: ContributionTracker::new(n),
            rows: (0..batch)
                .map(|i| ActorRow {
                    stg: Stg::new(&budget),
                    rtg: conditioning.target_return,
                    t: 0,
                    order: (0..n).collect(),
                    last_q: vec![0.0; n],
                    last_value: 0.0,
                    rng: SplitMix64::new(madt_envs::seed::derive_seed(seed, 0xC4, i as u64)),
                })
                .collect(),
            conditioning,
            task,
            step: ActStep::default(),
        })
    }

    /// The same actor sampling continuous actions with the Gaussian head's standard deviation
    /// times `scale` (its log-std plus `ln scale`), and recording their log-probabilities
    /// under that narrower or wider policy. Fine-tuning's `ppo.action_std_scale`.
    pub fn with_std_scale(mut self, scale: f32) -> anyhow::Result<Self> {
        anyhow::ensure!(
            scale.is_finite() && scale > 0.0,
            "a standard deviation's scale must be finite and > 0, got {scale}"
        );
        self.log_std_shift = scale.ln();
        Ok(self)
    }

    /// Takes `model`'s current weights (after an optimiser step); call between episodes.
    pub fn refresh(&mut self, model: &DecisionTransformer) -> anyhow::Result<()> {
        Ok(self.decoder.refresh(model)?)
    }

    /// Row `row` draws from the stream of `seed` from now on.
    pub fn reseed(&mut self, row: usize, seed: u64) -> anyhow::Result<()> {
        self.check_rows(&[row])?;
        self.rows[row].rng = SplitMix64::new(seed);
        Ok(())
    }

    /// Steps `row`'s episode has taken (0 before its first action).
    pub fn episode_step(&self, row: usize) -> anyhow::Result<usize> {
        self.check_rows(&[row])?;
        Ok(self.rows[row].t as usize)
    }

    /// Checks that `rows` are distinct rows of the batch.
    fn check_rows(&self, rows: &[usize]) -> anyhow::Result<()> {
        let mut seen = vec![false; self.rows.len()];
        for &r in rows {
            anyhow::ensure!(
                r < seen.len() && !std::mem::replace(&mut seen[r], true),
                "rows {rows:?}: distinct rows below {} expected",
                seen.len()
            );
        }
        Ok(())
    }

    /// The running APM contributions behind [`OrderRule::ByContribution`], by agent id.
    pub fn contributions(&self) -> &[f32] {
        self.tracker.contributions()
    }

    /// Continues from saved contributions (a fine-tuning run's).
    pub fn set_contributions(&mut self, contributions: &[f32]) -> anyhow::Result<()> {
        self.tracker.reset();
        Ok(self.tracker.update(contributions)?)
    }

    /// The agents' order in `row`'s current episode.
    pub fn order(&self, row: usize) -> anyhow::Result<&[usize]> {
        self.check_rows(&[row])?;
        Ok(&self.rows[row].order)
    }

    /// Starts an episode in `row`: the order by the rule, the window left-padded as in
    /// training, the RTG and STG at the conditioning's target and budgets.
    pub fn begin_episode(&mut self, row: usize) -> anyhow::Result<()> {
        self.check_rows(&[row])?;
        let order = match self.rule {
            OrderRule::ById => AgentOrder::identity(self.task.n_agents),
            OrderRule::ByContribution => self.tracker.order()?,
        };
        self.decoder.reset(row)?;
        self.decoder.pad(&[row], order.as_slice())?;
        let r = &mut self.rows[row];
        r.order = order.as_slice().to_vec();
        r.stg.reset();
        r.rtg = self.conditioning.target_return;
        r.t = 0;
        r.last_q.fill(0.0);
        r.last_value = 0.0;
        Ok(())
    }

    /// The conditioning tokens of `row` now: the scaled RTG and the normalised STG.
    fn tokens(&self, row: usize, stg: &mut Vec<f32>) -> f32 {
        let c = &self.conditioning;
        let r = &self.rows[row];
        stg.extend(
            r.stg
                .remaining()
                .iter()
                .zip(&c.stg_scale)
                .map(|(x, v)| x / v),
        );
        r.rtg * c.rtg_scale
    }

    /// Counts `row`'s last step's reward and violations down from its RTG and STG.
    fn observe_outcome(&mut self, row: usize, b: &StepBuffers) -> anyhow::Result<()> {
        let r = &mut self.rows[row];
        r.rtg -= b.reward;
        r.stg.update(&b.violations)?;
        Ok(())
    }

    /// One step of each of `rows` (distinct) from `buffers[i]`, row `rows[i]`'s env: its
    /// observations and masks and, after the episode's first step, the previous step's reward
    /// and violations. One decoder pass per token serves every row. Bad rows are refused before
    /// anything changes; after an error later in the step (an agent with no available action)
    /// the rows' episodes are not in a state to continue: start them again.
    pub fn act(&mut self, rows: &[usize], buffers: &[&StepBuffers]) -> anyhow::Result<&ActStep> {
        self.check_rows(rows)?;
        anyhow::ensure!(
            rows.len() == buffers.len(),
            "{} rows and {} buffers",
            rows.len(),
            buffers.len()
        );
        let (n, o) = (self.task.n_agents, self.task.obs_dim);
        let mut step = std::mem::take(&mut self.step);
        step.rtg.clear();
        step.stg.clear();
        let mut timesteps = Vec::with_capacity(rows.len());
        for (&row, b) in rows.iter().zip(buffers) {
            if self.rows[row].t > 0 {
                self.observe_outcome(row, b)?;
            }
            let rtg = self.tokens(row, &mut step.stg);
            step.rtg.push(rtg);
            timesteps.push(self.rows[row].t);
        }
        step.values.clear();
        step.values.extend_from_slice(
            self.decoder
                .begin_step(rows, &step.rtg, &step.stg, &timesteps)?,
        );
        for (i, &row) in rows.iter().enumerate() {
            if self.rule == OrderRule::ByContribution
                && let Some(alpha) = self.decoder.credit(row)
            {
                // alpha is in the previous step's acting order; the tracker wants agent ids.
                let r = &self.rows[row];
                let mut advantage = vec![0.0; n];
                for (pos, &agent) in r.order.iter().enumerate() {
                    advantage[agent] = alpha[pos] * (r.last_q[agent] - r.last_value);
                }
                self.tracker.update(&advantage)?;
            }
            self.rows[row].last_value = step.values[i];
        }
        let (discrete, dim) = match self.task.action {
            ActionKind::Discrete { n: na } => (true, na),
            ActionKind::Continuous { dim } => (false, dim),
        };
        step.log_probs.clear();
        step.log_probs.resize(rows.len() * n, 0.0);
        step.actions.clear();
        step.continuous.clear();
        step.sampled.clear();
        if discrete {
            step.actions.resize(rows.len() * n, 0);
        } else {
            step.continuous.resize(rows.len() * n * dim, 0.0);
            step.sampled.resize(rows.len() * n * dim, 0.0);
        }
        let mut agents = vec![0usize; rows.len()];
        let mut obs = vec![0f32; rows.len() * o];
        let mut chosen_u32 = vec![0u32; rows.len()];
        let mut chosen_f32 = vec![0f32; if discrete { 0 } else { rows.len() * dim }];
        let mut row_buf = vec![0f32; dim];
        let mut log_std_buf = vec![0f32; if discrete { 0 } else { dim }];
        for pos in 0..n {
            for (i, (&row, b)) in rows.iter().zip(buffers).enumerate() {
                let a = self.rows[row].order[pos];
                agents[i] = a;
                obs[i * o..(i + 1) * o].copy_from_slice(b.obs_of(a));
            }
            let heads = self.decoder.observe(rows, &agents, &obs)?;
            for (i, (&row, b)) in rows.iter().zip(buffers).enumerate() {
                let a = agents[i];
                let mode = self.mode;
                let rng = &mut self.rows[row].rng;
                if discrete {
                    row_buf.copy_from_slice(&heads.action[i * dim..(i + 1) * dim]);
                    let mask = &b.avail[a * dim..(a + 1) * dim];
                    categorical::log_softmax(&mut row_buf, Some(mask), dim)?;
                    let pick = categorical::choose(&row_buf, mode, rng)?;
                    chosen_u32[i] = pick as u32;
                    step.actions[i * n + a] = pick as u32;
                    step.log_probs[i * n + a] = row_buf[pick];
                } else {
                    let mean = &heads.action[i * dim..(i + 1) * dim];
                    let log_std = heads.log_std.context("a continuous head has a log-std")?;
                    let mut log_std = &log_std[i * dim..(i + 1) * dim];
                    if self.log_std_shift != 0.0 {
                        for (s, &l) in log_std_buf.iter_mut().zip(log_std) {
                            *s = l + self.log_std_shift;
                        }
                        log_std = &log_std_buf;
                    }
                    step.log_probs[i * n + a] =
                        gaussian::choose(mean, log_std, mode, rng, &mut row_buf);
                    let slot = &mut chosen_f32[i * dim..(i + 1) * dim];
                    for (x, v) in slot.iter_mut().zip(&row_buf) {
                        *x = v.clamp(-1.0, 1.0);
                    }
                    step.continuous[(i * n + a) * dim..(i * n + a + 1) * dim].copy_from_slice(slot);
                    step.sampled[(i * n + a) * dim..(i * n + a + 1) * dim]
                        .copy_from_slice(&row_buf);
                }
            }
            let taken = if discrete {
                ActionInput::Discrete(&chosen_u32)
            } else {
                ActionInput::Continuous(&chosen_f32)
            };
            let q = self.decoder.act(rows, &agents, taken)?.q;
            for (i, &row) in rows.iter().enumerate() {
                self.rows[row].last_q[agents[i]] = q[i];
            }
        }
        for &row in rows {
            self.rows[row].t += 1;
        }
        self.step = step;
        Ok(&self.step)
    }

    /// Ends `row`'s episode with its last step's outcome in `b`; returns the conditioning
    /// after it (scaled RTG, normalised STG), the query the last window's value needs.
    pub fn end_episode(&mut self, row: usize, b: &StepBuffers) -> anyhow::Result<(f32, Vec<f32>)> {
        self.check_rows(&[row])?;
        self.observe_outcome(row, b)?;
        let mut stg = Vec::with_capacity(self.task.n_safety);
        let rtg = self.tokens(row, &mut stg);
        Ok((rtg, stg))
    }
}

/// A checkpointed Decision Transformer acting in every environment of a `VecEnv` through one
/// [`DtActor`] (a behaviour policy for [`madt_data::record`]: evaluation and `collect`).
pub struct CheckpointPolicy {
    actor: DtActor,
    /// Why an env's episode could not start, reported at its first action.
    start_errors: Vec<Option<String>>,
}

impl CheckpointPolicy {
    /// Loads the checkpoint in `dir` for environments of `spec`, `envs` of them, conditioned
    /// as its `conditioning.json` says.
    pub fn load(dir: &Path, spec: &EnvSpec, envs: usize, seed: u64) -> anyhow::Result<Self> {
        crate::run_dir::verify(dir)?;
        Self::with_conditioning(dir, Conditioning::load(dir)?, spec, envs, seed)
    }

    /// Loads the checkpoint in `dir` with the given conditioning (the caller has checked it
    /// against its manifest, `run_dir::verify`). A fine-tuning checkpoint's running APM
    /// contributions carry on, so that its agents act in the order it trained in.
    pub fn with_conditioning(
        dir: &Path,
        conditioning: Conditioning,
        spec: &EnvSpec,
        envs: usize,
        seed: u64,
    ) -> anyhow::Result<Self> {
        crate::run_dir::check_env(dir, spec)?;
        let names: Vec<&str> = conditioning
            .budgets
            .iter()
            .map(|(n, _)| n.as_str())
            .collect();
        if names
            != spec
                .safety_kinds
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>()
        {
            bail!(
                "{}: budgets {names:?} do not match the env's safety kinds {:?}",
                dir.join(CONDITIONING).display(),
                spec.safety_kinds
            );
        }
        let task = task_of(spec)?;
        let (model, _) = load_checkpoint(dir, Some(&task), &Device::Cpu).with_context(|| {
            format!(
                "the checkpoint in {} does not fit {}",
                dir.display(),
                spec.id
            )
        })?;
        let mut actor = DtActor::new(&model, conditioning, envs, seed)?;
        if let Some(c) = crate::finetune::saved_contributions(dir)? {
            actor.set_contributions(&c)?;
        }
        Ok(Self {
            actor,
            start_errors: vec![None; envs],
        })
    }

    /// The actor, for a caller that feeds its rows without a `VecEnv` (the Python bindings):
    /// `begin_episode(row)` at each episode's start, then `act(rows, buffers)` every step.
    pub fn actor_mut(&mut self) -> &mut DtActor {
        &mut self.actor
    }
}

impl<E: MultiAgentEnv> BehaviourPolicy<E> for CheckpointPolicy {
    fn begin_episode(&mut self, i: usize, _env: &E) {
        self.start_errors[i] = self.actor.begin_episode(i).err().map(|e| format!("{e:#}"));
    }

    fn act(
        &mut self,
        i: usize,
        _env: &E,
        buffers: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let policy_error =
            |e: String| madt_data::DataError::Policy(format!("checkpoint policy in env {i}: {e}"));
        if let Some(e) = self.start_errors[i].take() {
            return Err(policy_error(format!("starting the episode: {e}")));
        }
        let step =
            (self.actor.act(&[i], &[buffers])).map_err(|e| policy_error(format!("{e:#}")))?;
        write_actions(step, 0, out);
        Ok(())
    }

    fn act_all(&mut self, envs: &VecEnv<E>, out: ActionsMut<'_>) -> madt_data::Result<()> {
        if let Some((i, e)) =
            (self.start_errors.iter_mut().enumerate()).find_map(|(i, e)| e.take().map(|e| (i, e)))
        {
            return Err(madt_data::DataError::Policy(format!(
                "checkpoint policy in env {i}: starting the episode: {e}"
            )));
        }
        let rows: Vec<usize> = (0..envs.len()).collect();
        let buffers: Vec<&StepBuffers> = rows.iter().map(|&i| envs.buffers(i)).collect();
        let step = self
            .actor
            .act(&rows, &buffers)
            .map_err(|e| madt_data::DataError::Policy(format!("checkpoint policy: {e:#}")))?;
        for (i, out) in out.per_env(envs.len()).into_iter().enumerate() {
            write_actions(step, i, out);
        }
        Ok(())
    }
}

/// Row `i`'s joint action of `step` into `out`.
fn write_actions(step: &ActStep, i: usize, out: ActionsMut<'_>) {
    match out {
        ActionsMut::Discrete(out) => {
            let n = out.len();
            out.copy_from_slice(&step.actions[i * n..(i + 1) * n]);
        }
        ActionsMut::Continuous(out) => {
            let n = out.len();
            out.copy_from_slice(&step.continuous[i * n..(i + 1) * n]);
        }
    }
}
