//! [`Rollout`]: `T` steps of `E` environments, time-major, with everything PPO and
//! PPO-Lagrangian need: per-agent observations, global state (critic input), availability
//! masks, actions and their log-probabilities, reward and cost values, rewards, per-kind
//! costs, terminated vs truncated, and the bootstrap values of the states after each step.

use crate::gae::{Segment, gae, normalise_across};
use crate::moments::{column_moments_across, pool, pool_moments};
use crate::{Alone, Collective};
use crate::{PpoError, Result};

/// Sizes of a rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutDims {
    /// Steps per environment `T`.
    pub steps: usize,
    /// Environments `E`.
    pub envs: usize,
    /// Agents `N`.
    pub n_agents: usize,
    /// Observation size per agent.
    pub obs_dim: usize,
    /// Critic input size (global state, plus STG for SO2-MADT).
    pub critic_dim: usize,
    /// Discrete actions per agent (0 for continuous).
    pub n_actions: usize,
    /// Continuous action dimensions per agent (0 for discrete).
    pub act_dim: usize,
    /// Cost signals (safety kinds) with a cost critic each (0 for plain PPO).
    pub n_costs: usize,
}

/// The environments `first..first + E` of a batch of `total` that a rollout of `E` holds (a
/// batch split across processes, [`share_of`](crate::share_of)); the whole batch is
/// `first = 0, total = E`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Share {
    /// The whole batch's index of the rollout's environment 0.
    pub first: usize,
    /// The whole batch's environments.
    pub total: usize,
}

impl Share {
    /// The whole batch of `envs`.
    pub fn whole(envs: usize) -> Self {
        Self {
            first: 0,
            total: envs,
        }
    }
}

/// One minibatch of the whole batch, as a process holding a [`Share`] of it sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SharedMinibatch {
    /// The rollout's samples in it, in the whole minibatch's order.
    pub samples: Vec<usize>,
    /// The whole minibatch's samples, over every share: a mean's gradient over it is each
    /// share's mean's gradient times `samples.len() / whole`, summed.
    pub whole: usize,
}

/// Rollout storage; sample `i = t * E + e` is environment `e` at step `t`.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// Sizes.
    pub dims: RolloutDims,
    /// `[T, E, N, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[T, E, critic_dim]`.
    pub critic_input: Vec<f32>,
    /// `[T, E, N, n_actions]`.
    pub avail: Vec<u8>,
    /// `[T, E, N]` discrete actions.
    pub actions: Vec<u32>,
    /// `[T, E, N, act_dim]` continuous actions as drawn (before any clipping to the box, so
    /// that their log-probabilities are the ones recorded).
    pub continuous_actions: Vec<f32>,
    /// `[T, E, N]`.
    pub log_probs: Vec<f32>,
    /// `[T, E]` `V(s_t)`.
    pub values: Vec<f32>,
    /// `[T, E]` `V(s_{t+1})`, or of the final state when step `t` truncated its episode.
    pub next_values: Vec<f32>,
    /// `[T, E, K]` cost values `V_c,k(s_t)`.
    pub cost_values: Vec<f32>,
    /// `[T, E, K]` cost values of the next (or final) state.
    pub next_cost_values: Vec<f32>,
    /// `[T, E]` team reward of step `t`.
    pub rewards: Vec<f32>,
    /// `[T, E, K]` cost of step `t` per kind.
    pub costs: Vec<f32>,
    /// `[T, E]` step `t` ended its episode by the task's rules.
    pub terminated: Vec<bool>,
    /// `[T, E]` step `t` ended its episode by the step limit.
    pub truncated: Vec<bool>,
    /// `[T, E]` reward advantages (after [`compute_advantages`](Self::compute_advantages)).
    pub advantages: Vec<f32>,
    /// `[T, E]` reward returns (critic targets).
    pub returns: Vec<f32>,
    /// `[T, E, K]` cost advantages.
    pub cost_advantages: Vec<f32>,
    /// `[T, E, K]` cost returns.
    pub cost_returns: Vec<f32>,
}

impl Rollout {
    /// Zeroed storage for `dims`.
    pub fn new(dims: RolloutDims) -> Self {
        let s = dims.steps * dims.envs;
        let a = s * dims.n_agents;
        let k = s * dims.n_costs;
        Self {
            dims,
            obs: vec![0.0; a * dims.obs_dim],
            critic_input: vec![0.0; s * dims.critic_dim],
            avail: vec![0; a * dims.n_actions],
            actions: vec![0; a],
            continuous_actions: vec![0.0; a * dims.act_dim],
            log_probs: vec![0.0; a],
            values: vec![0.0; s],
            next_values: vec![0.0; s],
            cost_values: vec![0.0; k],
            next_cost_values: vec![0.0; k],
            rewards: vec![0.0; s],
            costs: vec![0.0; k],
            terminated: vec![false; s],
            truncated: vec![false; s],
            advantages: vec![0.0; s],
            returns: vec![0.0; s],
            cost_advantages: vec![0.0; k],
            cost_returns: vec![0.0; k],
        }
    }

    /// Samples `T * E`.
    pub fn len(&self) -> usize {
        self.dims.steps * self.dims.envs
    }

    /// Whether the rollout holds no sample.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// GAE(gamma, lambda) per environment for the reward and for every cost kind, with
    /// terminated and truncated steps told apart (see [`gae`]).
    pub fn compute_advantages(&mut self, gamma: f32, lambda: f32) -> Result<()> {
        let (t, e, k) = (self.dims.steps, self.dims.envs, self.dims.n_costs);
        let column = |v: &[f32], env: usize, width: usize, kind: usize| -> Vec<f32> {
            (0..t).map(|s| v[(s * e + env) * width + kind]).collect()
        };
        let (mut adv, mut ret) = (vec![0.0; t], vec![0.0; t]);
        for env in 0..e {
            let terminated: Vec<bool> = (0..t).map(|s| self.terminated[s * e + env]).collect();
            let truncated: Vec<bool> = (0..t).map(|s| self.truncated[s * e + env]).collect();
            for kind in 0..=k {
                let (r, v, nv) = if kind == 0 {
                    (
                        column(&self.rewards, env, 1, 0),
                        column(&self.values, env, 1, 0),
                        column(&self.next_values, env, 1, 0),
                    )
                } else {
                    (
                        column(&self.costs, env, k, kind - 1),
                        column(&self.cost_values, env, k, kind - 1),
                        column(&self.next_cost_values, env, k, kind - 1),
                    )
                };
                let segment = Segment {
                    rewards: &r,
                    values: &v,
                    next_values: &nv,
                    terminated: &terminated,
                    truncated: &truncated,
                };
                gae(&segment, gamma, lambda, &mut adv, &mut ret)?;
                for s in 0..t {
                    let i = s * e + env;
                    if kind == 0 {
                        self.advantages[i] = adv[s];
                        self.returns[i] = ret[s];
                    } else {
                        self.cost_advantages[i * k + kind - 1] = adv[s];
                        self.cost_returns[i * k + kind - 1] = ret[s];
                    }
                }
            }
        }
        Ok(())
    }

    /// The samples split into `n` minibatches in an order shuffled by `rng`.
    pub fn minibatches(&self, n: usize, rng: &mut dyn rand::RngCore) -> Result<Vec<Vec<usize>>> {
        let whole = Share::whole(self.dims.envs);
        let batches = self.minibatches_in(n, whole, rng)?;
        Ok(batches.into_iter().map(|b| b.samples).collect())
    }

    /// [`minibatches`](Self::minibatches) of the whole batch that this rollout is the
    /// `share` of: every process draws the same split of the whole batch (from an `rng` in
    /// the same state) and keeps its own samples of each minibatch.
    pub fn minibatches_in(
        &self,
        n: usize,
        share: Share,
        rng: &mut dyn rand::RngCore,
    ) -> Result<Vec<SharedMinibatch>> {
        let (t, e) = (self.dims.steps, self.dims.envs);
        let len = t * check_share(share, e)?;
        if n == 0 || n > len {
            return Err(PpoError::Input {
                name: "minibatches",
                message: format!("{n} minibatches of {len} samples"),
            });
        }
        let mine = share.first..share.first + e;
        // Whole-batch sample `i` is environment `i % total` at step `i / total`.
        Ok(shuffled_split(len, n, rng)
            .into_iter()
            .map(|batch| SharedMinibatch {
                whole: batch.len(),
                samples: batch
                    .into_iter()
                    .filter(|i| mine.contains(&(i % share.total)))
                    .map(|i| (i / share.total) * e + i % share.total - share.first)
                    .collect(),
            })
            .collect())
    }
}

/// The whole batch's environments, when `share` can hold the rollout's `envs`.
fn check_share(share: Share, envs: usize) -> Result<usize> {
    if share.first + envs > share.total {
        return Err(PpoError::Input {
            name: "share",
            message: format!(
                "environments {}..{} of a batch of {}",
                share.first,
                share.first + envs,
                share.total
            ),
        });
    }
    Ok(share.total)
}

impl Rollout {
    /// The rollout cut into sequences of `chunk_length` steps of one environment (MAPPO's
    /// `data_chunk_length`), split into `n` minibatches of whole sequences in an order shuffled
    /// by `rng`. Each minibatch lists its samples time-major: with `M` sequences, entry
    /// `s * M + m` is step `s` of sequence `m`, so its first `M` entries are the sequences'
    /// first steps (where a recurrent network starts from the state recorded while acting).
    pub fn sequence_minibatches(
        &self,
        chunk_length: usize,
        n: usize,
        rng: &mut dyn rand::RngCore,
    ) -> Result<Vec<Vec<usize>>> {
        let whole = Share::whole(self.dims.envs);
        let batches = self.sequence_minibatches_in(chunk_length, n, whole, rng)?;
        Ok(batches.into_iter().map(|b| b.samples).collect())
    }

    /// [`sequence_minibatches`](Self::sequence_minibatches) of the whole batch that this
    /// rollout is the `share` of (see [`minibatches_in`](Self::minibatches_in)); each
    /// minibatch's samples are time-major over the sequences this process holds.
    pub fn sequence_minibatches_in(
        &self,
        chunk_length: usize,
        n: usize,
        share: Share,
        rng: &mut dyn rand::RngCore,
    ) -> Result<Vec<SharedMinibatch>> {
        let (t, e) = (self.dims.steps, self.dims.envs);
        let total = check_share(share, e)?;
        if chunk_length == 0 || !t.is_multiple_of(chunk_length) {
            return Err(PpoError::Input {
                name: "chunk_length",
                message: format!("{chunk_length} does not divide the rollout's {t} steps"),
            });
        }
        let sequences = total * (t / chunk_length);
        if n == 0 || n > sequences {
            return Err(PpoError::Input {
                name: "minibatches",
                message: format!("{n} minibatches of {sequences} sequences"),
            });
        }
        let mine = share.first..share.first + e;
        // Whole-batch sequence `q` is environment `q % total` from step
        // `(q / total) * chunk_length`.
        Ok(shuffled_split(sequences, n, rng)
            .into_iter()
            .map(|batch| {
                let whole = batch.len() * chunk_length;
                let kept: Vec<usize> = batch
                    .into_iter()
                    .filter(|q| mine.contains(&(q % total)))
                    .collect();
                let samples = (0..chunk_length)
                    .flat_map(|s| {
                        kept.iter().map(move |q| {
                            ((q / total) * chunk_length + s) * e + q % total - share.first
                        })
                    })
                    .collect();
                SharedMinibatch { samples, whole }
            })
            .collect())
    }
}

/// `0..len` shuffled by `rng` (Fisher-Yates) and cut into exactly `n` parts whose sizes differ
/// by at most one.
fn shuffled_split(len: usize, n: usize, rng: &mut dyn rand::RngCore) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..len).collect();
    for i in (1..order.len()).rev() {
        order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    let (base, extra) = (len / n, len % n);
    let mut start = 0;
    (0..n)
        .map(|i| {
            let part = base + usize::from(i < extra);
            start += part;
            order[start - part..start].to_vec()
        })
        .collect()
}

/// PPO-Lagrangian's combined advantage `(A_r - sum_k lambda_k A_c,k) / (1 + sum_k lambda_k)`
/// (the normalisation keeps its scale as the multipliers grow), per sample.
///
/// # Shapes
/// - `reward`: `[M]`; `costs`: `[M, K]` row-major; `lambda`: `[K]`; output `[M]`
pub fn lagrangian_advantages(reward: &[f32], costs: &[f32], lambda: &[f32]) -> Result<Vec<f32>> {
    let k = lambda.len();
    check_costs(reward, costs, k)?;
    let scale = 1.0 + lambda.iter().sum::<f32>();
    Ok(reward
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let c: f32 = (0..k).map(|j| lambda[j] * costs[i * k + j]).sum();
            (r - c) / scale
        })
        .collect())
}

/// PPO-Lagrangian's advantages as every learner here forms them: the reward's advantages and
/// each cost's (`costs [M, K]`) standardised over the batch, so that `lambda` alone says how
/// much a constraint weighs against the return whatever the scales of reward and cost; then
/// [`lagrangian_advantages`], and the result standardised. Without costs (`K = 0`), the
/// standardised reward advantages.
///
/// # Shapes
/// - `reward`: `[M]`; `costs`: `[M, K]` row-major; `lambda`: `[K]`; output `[M]`
pub fn constrained_advantages(reward: &[f32], costs: &[f32], lambda: &[f32]) -> Result<Vec<f32>> {
    constrained_advantages_across(reward, costs, lambda, &Alone)
}

/// [`constrained_advantages`] of this process's share of a batch, standardised with the
/// whole batch's moments.
pub fn constrained_advantages_across(
    reward: &[f32],
    costs: &[f32],
    lambda: &[f32],
    across: &dyn Collective,
) -> Result<Vec<f32>> {
    let k = lambda.len();
    let mut advantages = reward.to_vec();
    normalise_across(&mut advantages, across);
    if k > 0 {
        check_costs(reward, costs, k)?;
        let mut costs = costs.to_vec();
        for j in 0..k {
            let mut column: Vec<f32> = costs.iter().skip(j).step_by(k).copied().collect();
            normalise_across(&mut column, across);
            for (i, a) in column.into_iter().enumerate() {
                costs[i * k + j] = a;
            }
        }
        advantages = lagrangian_advantages(&advantages, &costs, lambda)?;
        normalise_across(&mut advantages, across);
    }
    Ok(advantages)
}

fn check_costs(reward: &[f32], costs: &[f32], k: usize) -> Result<()> {
    if costs.len() == reward.len() * k {
        return Ok(());
    }
    Err(PpoError::Input {
        name: "costs",
        message: format!(
            "{} values for {} samples x {k} kinds",
            costs.len(),
            reward.len()
        ),
    })
}

/// Running mean and variance of value targets (MAPPO's value normalisation): the critic
/// predicts normalised values; GAE works on denormalised ones.
///
/// Serialised for a checkpoint; read back only with a finite mean, a variance and a count
/// that are finite and not negative (the count above 0).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "RawValueNorm")]
pub struct ValueNorm {
    mean: f64,
    var: f64,
    count: f64,
}

#[derive(serde::Deserialize)]
struct RawValueNorm {
    mean: f64,
    var: f64,
    count: f64,
}

impl TryFrom<RawValueNorm> for ValueNorm {
    type Error = PpoError;

    fn try_from(r: RawValueNorm) -> Result<Self> {
        let finite = r.mean.is_finite() && r.var.is_finite() && r.count.is_finite();
        if !(finite && r.var >= 0.0 && r.count > 0.0) {
            return Err(PpoError::Input {
                name: "ValueNorm",
                message: format!(
                    "mean {}, variance {} and count {} must be finite, the variance >= 0, the \
                     count > 0",
                    r.mean, r.var, r.count
                ),
            });
        }
        Ok(Self {
            mean: r.mean,
            var: r.var,
            count: r.count,
        })
    }
}

impl Default for ValueNorm {
    fn default() -> Self {
        Self {
            mean: 0.0,
            var: 1.0,
            count: 1e-4,
        }
    }
}

impl ValueNorm {
    /// Folds a batch of targets into the statistics (parallel Welford).
    pub fn update(&mut self, targets: &[f32]) {
        let batch = targets.iter().map(|x| f64::from(*x));
        pool_moments(&mut self.mean, &mut self.var, self.count, batch);
        self.count += targets.len() as f64;
    }

    /// [`update`](Self::update) with this process's share of a batch split across
    /// processes: the whole batch's moments enter the statistics.
    pub fn update_across(&mut self, targets: &[f32], across: &dyn Collective) {
        if across.size() == 1 {
            return self.update(targets);
        }
        let moments = column_moments_across(targets, 1, across)[0];
        pool(&mut self.mean, &mut self.var, self.count, moments);
        self.count += moments.0;
    }

    /// `(mean, variance, count)`.
    pub(crate) fn moments(&self) -> (f64, f64, f64) {
        (self.mean, self.var, self.count)
    }

    /// `(x - mean) / std`.
    pub fn normalise(&self, x: f32) -> f32 {
        ((f64::from(x) - self.mean) / self.std()) as f32
    }

    /// `x * std + mean`.
    pub fn denormalise(&self, x: f32) -> f32 {
        (f64::from(x) * self.std() + self.mean) as f32
    }

    /// The running standard deviation (at least 1e-4).
    pub fn std(&self) -> f64 {
        self.var.max(1e-8).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims(steps: usize, envs: usize, n_costs: usize) -> RolloutDims {
        RolloutDims {
            steps,
            envs,
            n_agents: 2,
            obs_dim: 3,
            critic_dim: 4,
            n_actions: 5,
            act_dim: 0,
            n_costs,
        }
    }

    #[test]
    fn advantages_follow_each_environments_column() {
        // Two envs; env 1 has env 0's data shifted, costs equal the rewards.
        let mut r = Rollout::new(dims(3, 2, 1));
        for t in 0..3 {
            for e in 0..2 {
                let i = t * 2 + e;
                r.rewards[i] = (t + 1) as f32 + e as f32;
                r.costs[i] = r.rewards[i];
                r.values[i] = 0.5;
                r.cost_values[i] = 0.5;
                r.next_values[i] = 0.5;
                r.next_cost_values[i] = 0.5;
            }
        }
        r.terminated[2 * 2] = true; // env 0 terminates at its last step
        r.truncated[2 + 1] = true; // env 1 truncates at step 1
        r.compute_advantages(0.9, 0.8).unwrap();
        for e in 0..2 {
            let col = |v: &[f32]| (0..3).map(|t| v[t * 2 + e]).collect::<Vec<_>>();
            let (rw, vv, nv) = (col(&r.rewards), col(&r.values), col(&r.next_values));
            let term: Vec<bool> = (0..3).map(|t| r.terminated[t * 2 + e]).collect();
            let trunc: Vec<bool> = (0..3).map(|t| r.truncated[t * 2 + e]).collect();
            let (mut a, mut ret) = (vec![0.0; 3], vec![0.0; 3]);
            let seg = Segment {
                rewards: &rw,
                values: &vv,
                next_values: &nv,
                terminated: &term,
                truncated: &trunc,
            };
            gae(&seg, 0.9, 0.8, &mut a, &mut ret).unwrap();
            assert_eq!(col(&r.advantages), a);
            assert_eq!(col(&r.returns), ret);
            assert_eq!(col(&r.cost_advantages), a, "costs equal rewards here");
        }
    }

    #[test]
    fn sequence_minibatches_partition_the_samples_into_whole_sequences() {
        use rand::SeedableRng;
        let r = Rollout::new(dims(6, 3, 0));
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let batches = r.sequence_minibatches(2, 4, &mut rng).unwrap();
        assert_eq!(batches.len(), 4);
        let mut seen: Vec<usize> = batches.iter().flatten().copied().collect();
        seen.sort_unstable();
        assert_eq!(seen, (0..18).collect::<Vec<_>>());
        for b in &batches {
            let m = b.len() / 2;
            for q in 0..m {
                // Step 1 of a sequence is the same env one step after its step 0.
                assert_eq!(b[m + q], b[q] + 3, "{b:?}");
                assert_eq!((b[q] / 3) % 2, 0, "a sequence starts at a chunk boundary");
            }
        }
        assert!(r.sequence_minibatches(4, 1, &mut rng).is_err());
        assert!(r.sequence_minibatches(0, 1, &mut rng).is_err());
        assert!(r.sequence_minibatches(2, 10, &mut rng).is_err());
    }

    /// The whole batch's sample of a share's sample `i` (`e` envs from `first` of `total`).
    fn whole_index(i: usize, e: usize, first: usize, total: usize) -> usize {
        (i / e) * total + first + i % e
    }

    /// Shares of 1 and 3 environments of a batch of 4 see, minibatch by minibatch, the whole
    /// batch's samples (in its order), and the sizes of its minibatches.
    #[test]
    fn shares_keep_their_samples_of_the_whole_batchs_minibatches() {
        use rand::SeedableRng;
        let (t, shares) = (6, [(0, 1), (1, 3)]);
        let whole = Rollout::new(dims(t, 4, 0));
        for recurrent in [false, true] {
            let split = |r: &Rollout, share: Share| {
                let mut rng = rand::rngs::StdRng::seed_from_u64(7);
                match recurrent {
                    true => r.sequence_minibatches_in(2, 3, share, &mut rng).unwrap(),
                    false => r.minibatches_in(3, share, &mut rng).unwrap(),
                }
            };
            let all = split(&whole, Share::whole(4));
            let parts: Vec<Vec<SharedMinibatch>> = shares
                .iter()
                .map(|&(first, e)| split(&Rollout::new(dims(t, e, 0)), Share { first, total: 4 }))
                .collect();
            for (b, batch) in all.iter().enumerate() {
                assert_eq!(batch.whole, batch.samples.len());
                let mut seen = Vec::new();
                for (&(first, e), part) in shares.iter().zip(&parts) {
                    assert_eq!(part[b].whole, batch.whole);
                    let mapped: Vec<usize> = part[b]
                        .samples
                        .iter()
                        .map(|&i| whole_index(i, e, first, 4))
                        .collect();
                    let kept: Vec<usize> = batch
                        .samples
                        .iter()
                        .copied()
                        .filter(|i| (first..first + e).contains(&(i % 4)))
                        .collect();
                    if recurrent {
                        // Time-major over the share's sequences: the same samples.
                        let (mut a, mut k) = (mapped.clone(), kept);
                        a.sort_unstable();
                        k.sort_unstable();
                        assert_eq!(a, k, "minibatch {b}");
                    } else {
                        assert_eq!(mapped, kept, "minibatch {b}");
                    }
                    seen.extend(mapped);
                }
                seen.sort_unstable();
                let mut want = batch.samples.clone();
                want.sort_unstable();
                assert_eq!(seen, want);
            }
        }
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let r = Rollout::new(dims(t, 3, 0));
        assert!(
            r.minibatches_in(2, Share { first: 2, total: 4 }, &mut rng)
                .is_err()
        );
    }

    /// A value norm fed a share of each batch, with the other share's sums beside it, keeps
    /// the statistics of the whole batches.
    #[test]
    fn value_norms_across_shares_keep_the_whole_batchs_statistics() {
        let (mut whole, mut share) = (ValueNorm::default(), ValueNorm::default());
        for batch in [[1.0f32, 4.0, -2.0, 0.5], [3.0, 3.5, 10.0, -1.0]] {
            whole.update(&batch);
            let (mine, other) = batch.split_at(1);
            share.update_across(mine, &crate::collective::Beside { mine, other });
        }
        let (a, b) = (whole.moments(), share.moments());
        assert_eq!(a.2, b.2);
        assert!(
            (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12,
            "{a:?} {b:?}"
        );
    }

    /// Advantages standardised across shares: with [`Alone`] the whole batch's; the shares'
    /// sums give the same values to rounding.
    #[test]
    fn advantages_across_shares_are_the_whole_batchs() {
        let all = [0.5f32, -2.0, 3.0, 1.0, 0.25, 7.0];
        let whole = constrained_advantages(&all, &[], &[]).unwrap();
        let beside = crate::collective::Beside {
            mine: &all[..2],
            other: &all[2..],
        };
        let first = constrained_advantages_across(&all[..2], &[], &[], &beside);
        for (a, b) in first.unwrap().iter().zip(&whole) {
            assert!((a - b).abs() < 1e-6, "{a} {b}");
        }
    }

    #[test]
    fn minibatches_partition_the_samples() {
        use rand::SeedableRng;
        let r = Rollout::new(dims(5, 3, 0));
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let mb = r.minibatches(4, &mut rng).unwrap();
        assert_eq!(mb.len(), 4);
        // 15 samples in 4: sizes 4, 4, 4, 3 (a ceiling split would give 4, 4, 4, 3 too, but
        // 9 in 4 would come out as 3 minibatches of 3).
        assert_eq!(mb.iter().map(Vec::len).collect::<Vec<_>>(), [4, 4, 4, 3]);
        let nine = Rollout::new(dims(3, 3, 0));
        let sizes: Vec<usize> = nine
            .minibatches(4, &mut rng)
            .unwrap()
            .iter()
            .map(Vec::len)
            .collect();
        assert_eq!(sizes, [3, 2, 2, 2]);
        let mut all: Vec<usize> = mb.concat();
        all.sort();
        assert_eq!(all, (0..15).collect::<Vec<_>>());
        assert!(r.minibatches(0, &mut rng).is_err());
        assert!(r.minibatches(16, &mut rng).is_err());
    }

    #[test]
    fn lagrangian_advantage_and_value_norm() {
        let a = lagrangian_advantages(&[1.0, 2.0], &[1.0, 0.0, 4.0, 2.0], &[0.5, 1.0]).unwrap();
        assert!((a[0] - (1.0 - 0.5) / 2.5).abs() < 1e-6);
        assert!((a[1] - (2.0 - 2.0 - 2.0) / 2.5).abs() < 1e-6);
        assert_eq!(
            lagrangian_advantages(&[1.0], &[1.0], &[0.0]).unwrap(),
            [1.0]
        );
        assert!(lagrangian_advantages(&[1.0], &[1.0], &[0.0, 0.0]).is_err());
        let mut n = ValueNorm::default();
        let xs: Vec<f32> = (0..1000).map(|i| 10.0 + (i % 7) as f32).collect();
        n.update(&xs[..400]);
        n.update(&xs[400..]);
        let mean = xs.iter().sum::<f32>() / 1000.0;
        assert!(n.normalise(mean).abs() < 1e-3);
        assert!((n.denormalise(n.normalise(12.5)) - 12.5).abs() < 1e-4);
    }
}
