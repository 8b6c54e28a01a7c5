//! A MAPPO run split across processes ([`crate::distributed`]): which environments of the
//! whole batch this process steps, the action draws of the others' rows it passes over, and
//! the checkpoint's whole-batch state gathered from, and cut back into, the shares.

use std::ops::Range;

use madt_envs::VecEnvState;
use madt_ppo::{RewardScale, Share};
use serde::{Deserialize, Serialize};

use super::Learner;
use super::rollout::MemoryState;
use crate::distributed::Group;

/// This process's part of the run: environments `envs` of the config's `total`.
pub(super) struct Sharing<'a> {
    pub group: &'a Group,
    pub envs: Range<usize>,
    pub total: usize,
}

impl<'a> Sharing<'a> {
    /// The share of `total` environments that `group`'s rank steps.
    pub fn new(group: &'a Group, total: usize) -> anyhow::Result<Self> {
        let envs = madt_ppo::share_of(total, group.rank(), group.size())?;
        Ok(Self { group, envs, total })
    }

    /// As the rollout's minibatches see it.
    pub fn share(&self) -> Share {
        Share {
            first: self.envs.start,
            total: self.total,
        }
    }

    /// Whether the process holds the whole batch.
    pub fn is_whole(&self) -> bool {
        self.envs.len() == self.total
    }

    /// The stream the actors draw this process's rows from: `rng` passing over the draws of
    /// the other processes' rows, so that every process's stream stays where one process
    /// drawing the whole batch would have it. The actors draw `per_row` values a row (one
    /// for a categorical action, two per dimension for a Gaussian one), a block of rows per
    /// policy (one shared: every agent's rows; one per agent: that agent's), each block the
    /// whole batch's envs in order.
    pub fn draws<'r>(
        &self,
        rng: &'r mut dyn rand::RngCore,
        rows_per_env: usize,
        per_row: usize,
    ) -> SkippingRng<'r> {
        let per_env = rows_per_env * per_row;
        SkippingRng {
            inner: rng,
            block: self.envs.len() * per_env,
            before: self.envs.start * per_env,
            after: (self.total - self.envs.end) * per_env,
            at: 0,
        }
    }
}

/// [`Sharing::draws`]'s stream: before each block of `block` draws of its own, `before` of
/// the others'; after it, `after`.
pub(super) struct SkippingRng<'r> {
    inner: &'r mut dyn rand::RngCore,
    block: usize,
    before: usize,
    after: usize,
    at: usize,
}

impl SkippingRng<'_> {
    fn pass(&mut self, draws: usize) {
        for _ in 0..draws {
            self.inner.next_u64();
        }
    }
}

impl rand::RngCore for SkippingRng<'_> {
    fn next_u32(&mut self) -> u32 {
        self.next_u64() as u32
    }

    fn next_u64(&mut self) -> u64 {
        if self.at.is_multiple_of(self.block) {
            self.pass(self.before);
        }
        let v = self.inner.next_u64();
        self.at += 1;
        if self.at.is_multiple_of(self.block) {
            self.pass(self.after);
        }
        v
    }

    fn fill_bytes(&mut self, dest: &mut [u8]) {
        for chunk in dest.chunks_mut(8) {
            let v = self.next_u64().to_le_bytes();
            chunk.copy_from_slice(&v[..chunk.len()]);
        }
    }
}

/// What of a checkpoint each process holds its own share of.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct ShareState {
    pub envs: VecEnvState,
    pub memory: Option<MemoryState>,
    pub reward_scale: Option<RewardScale>,
}

impl ShareState {
    /// Every process's share joined into the whole batch's state, on every process.
    pub fn joined_across(self, sharing: &Sharing<'_>) -> anyhow::Result<Self> {
        if sharing.is_whole() {
            return Ok(self);
        }
        let parts: Vec<Self> = sharing
            .group
            .gather_bytes(&serde_json::to_vec(&self)?)
            .iter()
            .map(|b| serde_json::from_slice(b))
            .collect::<Result<_, _>>()?;
        let envs: Vec<VecEnvState> = parts.iter().map(|p| p.envs.clone()).collect();
        let memory: Option<Vec<MemoryState>> = parts.iter().map(|p| p.memory.clone()).collect();
        let scales: Option<Vec<RewardScale>> =
            parts.iter().map(|p| p.reward_scale.clone()).collect();
        Ok(Self {
            envs: VecEnvState::joined(&envs)?,
            memory: memory.map(|m| MemoryState::joined(&m)).transpose()?,
            reward_scale: scales.map(|s| RewardScale::joined(&s)).transpose()?,
        })
    }

    /// This process's share of the whole batch's state.
    pub fn share(&self, sharing: &Sharing<'_>) -> anyhow::Result<Self> {
        let (envs, total) = (sharing.envs.clone(), sharing.total);
        anyhow::ensure!(
            self.envs.episodes.len() == total,
            "the checkpoint holds {} environments, the config {total}",
            self.envs.episodes.len()
        );
        Ok(Self {
            envs: self.envs.slice(envs.clone())?,
            memory: self
                .memory
                .as_ref()
                .map(|m| m.slice(envs.clone(), total))
                .transpose()?,
            reward_scale: self
                .reward_scale
                .as_ref()
                .map(|s| s.slice(envs))
                .transpose()?,
        })
    }
}

impl Learner {
    /// Every network's parameters, actors then critics.
    fn parameters(&self) -> Vec<&[f32]> {
        let actors = self.actors.policies().iter().flat_map(|p| p.params());
        let critics = self.critics.iter().flat_map(|c| c.net().params());
        actors.chain(critics).collect()
    }

    /// Every network's parameters set to rank 0's.
    pub(super) fn take_roots_parameters(&mut self, group: &Group) {
        if group.size() == 1 {
            return;
        }
        let actors = self
            .actors
            .policies_mut()
            .iter_mut()
            .flat_map(|p| p.params_mut());
        let critics = self
            .critics
            .iter_mut()
            .flat_map(|c| c.net_mut().params_mut());
        for part in actors.chain(critics) {
            group.broadcast(part);
        }
    }

    /// Fails, on every rank, when the ranks' parameters differ.
    pub(super) fn check_agreement(&self, group: &Group, env_steps: u64) -> anyhow::Result<()> {
        if group.size() == 1 {
            return Ok(());
        }
        let sum = crate::distributed::checksum(self.parameters());
        group.agree(&format!("the parameters after {env_steps} env steps"), sum)
    }
}
