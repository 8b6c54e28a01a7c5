//! The replay of whole episodes (pymarl's `EpisodeBatch` buffer): each episode's
//! observations, states and action masks at every step and after its last, its joint
//! actions, rewards and whether it terminated, padded to the env's episode limit; sampled
//! `batch_size` episodes at a time, without replacement, into time-major batches for the
//! recurrent agents.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Sizes of one step of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct EpisodeDims {
    pub agents: usize,
    pub obs: usize,
    pub state: usize,
    pub actions: usize,
    /// The longest episode: the env's `episode_limit`.
    pub limit: usize,
}

impl EpisodeDims {
    /// The sizes of episodes of agents laid out as `layout` in environments of `spec`, whose
    /// episode limit (the replay's padding) must be at least 1.
    pub(crate) fn of(
        layout: &crate::qmix::networks::InputLayout,
        spec: &madt_envs::EnvSpec,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(
            spec.episode_limit > 0,
            "{}: episode_limit 0; whole-episode replays pad to the env's limit",
            spec.id
        );
        Ok(Self {
            agents: layout.n_agents,
            obs: layout.obs_dim,
            state: spec.state_dim,
            actions: layout.n_actions,
            limit: spec.episode_limit,
        })
    }

    fn widths(&self) -> [usize; 3] {
        let l = self.limit + 1;
        [
            l * self.agents * self.obs,
            l * self.state,
            l * self.agents * self.actions,
        ]
    }
}

/// An episode as it is played: `steps + 1` observations, states and masks (the last after
/// its last step), `steps` joint actions and rewards. A checkpoint keeps the running ones.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct Episode {
    pub obs: Vec<f32>,
    pub state: Vec<f32>,
    pub avail: Vec<u8>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    /// Ended by the task's rules (no bootstrap after its last step); a truncated one is not.
    pub terminated: bool,
}

impl Episode {
    /// Adds what the agents see at the next step.
    pub(crate) fn observe(&mut self, b: &madt_envs::StepBuffers) {
        self.obs.extend_from_slice(&b.obs);
        self.state.extend_from_slice(&b.state);
        self.avail.extend_from_slice(&b.avail);
    }

    /// Steps played.
    pub(crate) fn steps(&self) -> usize {
        self.rewards.len()
    }

    /// Whether its values are those of at most `d.limit` steps of `d`'s sizes: `steps() + 1`
    /// observations, states and masks, `steps()` joint actions, each action below
    /// `d.actions`.
    pub(crate) fn fits(&self, d: &EpisodeDims) -> bool {
        let t = self.steps();
        let per_step = [d.agents * d.obs, d.state, d.agents * d.actions];
        t <= d.limit
            && [self.obs.len(), self.state.len(), self.avail.len()] == per_step.map(|w| (t + 1) * w)
            && self.actions.len() == t * d.agents
            && self.actions.iter().all(|&u| (u as usize) < d.actions)
    }
}

/// The ring of episodes.
#[derive(Debug, Clone)]
pub(crate) struct EpisodeBuffer {
    dims: EpisodeDims,
    capacity: usize,
    len: usize,
    next: usize,
    /// Per slot, `[limit + 1, ...]` padded with zeros past the episode's end.
    obs: Vec<f32>,
    state: Vec<f32>,
    avail: Vec<u8>,
    /// Per slot, `[limit, N]` and `[limit]`.
    actions: Vec<u32>,
    rewards: Vec<f32>,
    steps: Vec<u32>,
    terminated: Vec<bool>,
}

/// A sampled batch of `B` episodes cut to the longest one's `T` steps, time-major.
///
/// # Shapes
/// - `obs`: `[T + 1, B, N, obs]`; `state`: `[T + 1, B, state]`; `avail`: `[T + 1, B, N, A]`
/// - `actions`: `[T, B, N]`; `rewards`, `terminated`, `mask` (the step was played): `[T, B]`
#[derive(Debug, Clone, Default)]
pub(crate) struct EpisodeBatch {
    pub steps: usize,
    pub episodes: usize,
    pub obs: Vec<f32>,
    pub state: Vec<f32>,
    pub avail: Vec<u8>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub mask: Vec<bool>,
}

impl EpisodeBuffer {
    /// An empty ring of `capacity` episodes (its storage grows as it fills).
    pub(crate) fn new(dims: EpisodeDims, capacity: usize) -> Self {
        Self {
            dims,
            capacity,
            len: 0,
            next: 0,
            obs: Vec::new(),
            state: Vec::new(),
            avail: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            steps: Vec::new(),
            terminated: Vec::new(),
        }
    }

    /// Episodes held.
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// Where the next episode goes (the oldest, once full).
    pub(crate) fn next(&self) -> usize {
        self.next
    }

    /// Adds `e`, over the oldest once full.
    pub(crate) fn push(&mut self, e: &Episode) -> anyhow::Result<()> {
        let d = self.dims;
        let t = e.steps();
        let [obs_w, state_w, avail_w] = d.widths();
        anyhow::ensure!(
            t >= 1 && e.fits(&d),
            "an episode of {t} steps ({} observation, {} state, {} mask and {} action values) \
             does not fit the replay's 1..={} steps (the env's episode_limit) of {d:?}",
            e.obs.len(),
            e.state.len(),
            e.avail.len(),
            e.actions.len(),
            d.limit
        );
        fn put<T: Copy + Default>(v: &mut Vec<T>, at: usize, width: usize, row: &[T]) {
            if v.len() < (at + 1) * width {
                v.resize((at + 1) * width, T::default());
            }
            let slot = &mut v[at * width..(at + 1) * width];
            slot[..row.len()].copy_from_slice(row);
            slot[row.len()..].fill(T::default());
        }
        let at = self.next;
        put(&mut self.obs, at, obs_w, &e.obs);
        put(&mut self.state, at, state_w, &e.state);
        put(&mut self.avail, at, avail_w, &e.avail);
        put(&mut self.actions, at, d.limit * d.agents, &e.actions);
        put(&mut self.rewards, at, d.limit, &e.rewards);
        put(&mut self.steps, at, 1, &[t as u32]);
        put(&mut self.terminated, at, 1, &[e.terminated]);
        self.next = (at + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        Ok(())
    }

    /// `b` episodes drawn without replacement into `out`.
    pub(crate) fn sample(
        &self,
        b: usize,
        rng: &mut impl Rng,
        out: &mut EpisodeBatch,
    ) -> anyhow::Result<()> {
        anyhow::ensure!(
            b > 0 && b <= self.len,
            "a batch of {b} episodes from a replay of {}",
            self.len
        );
        let picked = rand::seq::index::sample(rng, self.len, b).into_vec();
        self.gather(&picked, out);
        Ok(())
    }

    /// Every episode held, oldest first, into `out` (an on-policy learner's batch: the ring
    /// as long as the batch holds the latest episodes).
    pub(crate) fn latest(&self, out: &mut EpisodeBatch) -> anyhow::Result<()> {
        anyhow::ensure!(self.len > 0, "a batch from an empty replay");
        let first = if self.len < self.capacity {
            0
        } else {
            self.next
        };
        let slots: Vec<usize> = (0..self.len).map(|k| (first + k) % self.capacity).collect();
        self.gather(&slots, out);
        Ok(())
    }

    /// The episodes in slots `picked`, cut to the longest, into `out`.
    fn gather(&self, picked: &[usize], out: &mut EpisodeBatch) {
        let d = self.dims;
        let t = picked
            .iter()
            .map(|&i| self.steps[i] as usize)
            .max()
            .unwrap_or(0);
        let b = picked.len();
        let [obs_w, state_w, avail_w] = d.widths();
        let (o, s, a) = (d.agents * d.obs, d.state, d.agents * d.actions);
        out.steps = t;
        out.episodes = b;
        for v in [&mut out.obs, &mut out.state, &mut out.rewards] {
            v.clear();
        }
        out.avail.clear();
        out.actions.clear();
        out.terminated.clear();
        out.mask.clear();
        for step in 0..=t {
            for &i in picked {
                out.obs
                    .extend_from_slice(&self.obs[i * obs_w + step * o..][..o]);
                out.state
                    .extend_from_slice(&self.state[i * state_w + step * s..][..s]);
                out.avail
                    .extend_from_slice(&self.avail[i * avail_w + step * a..][..a]);
            }
        }
        for step in 0..t {
            for &i in picked {
                let n = d.agents;
                let at = i * d.limit * n + step * n;
                out.actions.extend_from_slice(&self.actions[at..at + n]);
                out.rewards.push(self.rewards[i * d.limit + step]);
                let played = step < self.steps[i] as usize;
                out.mask.push(played);
                out.terminated
                    .push(self.terminated[i] && step + 1 == self.steps[i] as usize);
            }
        }
        debug_assert_eq!(out.rewards.len(), t * b);
    }

    /// Writes the episodes held, in their slots, to `path` (safetensors, a row per slot).
    pub(crate) fn save(&self, path: &Path) -> anyhow::Result<()> {
        let d = self.dims;
        let rows = self.len;
        let [obs_w, state_w, avail_w] = d.widths();
        let cpu = &Device::Cpu;
        let mut t = HashMap::new();
        t.insert(
            "obs".to_owned(),
            Tensor::from_slice(&self.obs, (rows, obs_w), cpu)?,
        );
        t.insert(
            "state".to_owned(),
            Tensor::from_slice(&self.state, (rows, state_w), cpu)?,
        );
        t.insert(
            "avail".to_owned(),
            Tensor::from_slice(&self.avail, (rows, avail_w), cpu)?,
        );
        let actions = (rows, d.limit * d.agents);
        t.insert(
            "actions".to_owned(),
            Tensor::from_slice(&self.actions, actions, cpu)?,
        );
        t.insert(
            "rewards".to_owned(),
            Tensor::from_slice(&self.rewards, (rows, d.limit), cpu)?,
        );
        t.insert(
            "steps".to_owned(),
            Tensor::from_slice(&self.steps, (rows, 1), cpu)?,
        );
        let terminated: Vec<u8> = self.terminated.iter().map(|&x| u8::from(x)).collect();
        t.insert(
            "terminated".to_owned(),
            Tensor::from_vec(terminated, (rows, 1), cpu)?,
        );
        candle_core::safetensors::save(&t, path)?;
        Ok(())
    }

    /// The buffer [`save`](Self::save) wrote to `path`, with `next` its next slot; refuses
    /// episodes of other sizes, more than `capacity` of them, a slot that does not fit, or an
    /// episode's length outside `1..=limit`.
    pub(crate) fn load(
        dims: EpisodeDims,
        capacity: usize,
        path: &Path,
        next: usize,
    ) -> anyhow::Result<Self> {
        let file = crate::run_dir::RingTensors::load(
            path,
            7,
            "steps",
            (capacity, next),
            "an episode replay",
        )?;
        let rows = file.rows();
        let read = |name: &str, width: usize| file.read(name, width);
        let [obs_w, state_w, avail_w] = dims.widths();
        let steps = read("steps", 1)?.to_vec1::<u32>()?;
        anyhow::ensure!(
            steps
                .iter()
                .all(|&t| (1..=dims.limit).contains(&(t as usize))),
            "{}: an episode's length is outside 1..={}",
            path.display(),
            dims.limit
        );
        let actions = read("actions", dims.limit * dims.agents)?.to_vec1::<u32>()?;
        anyhow::ensure!(
            actions.iter().all(|&a| (a as usize) < dims.actions),
            "{}: an action outside 0..{}",
            path.display(),
            dims.actions
        );
        Ok(Self {
            dims,
            capacity,
            len: rows,
            next,
            obs: read("obs", obs_w)?.to_vec1::<f32>()?,
            state: read("state", state_w)?.to_vec1::<f32>()?,
            avail: read("avail", avail_w)?.to_vec1::<u8>()?,
            actions,
            rewards: read("rewards", dims.limit)?.to_vec1::<f32>()?,
            steps,
            terminated: read("terminated", 1)?
                .to_vec1::<u8>()?
                .into_iter()
                .map(|x| x != 0)
                .collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DIMS: EpisodeDims = EpisodeDims {
        agents: 2,
        obs: 1,
        state: 1,
        actions: 3,
        limit: 4,
    };

    /// An episode of `t` steps whose values name the step (`10 * id + step`).
    fn episode(id: u32, t: usize, terminated: bool) -> Episode {
        let mut e = Episode {
            terminated,
            ..Default::default()
        };
        for step in 0..=t {
            let v = (10 * id) as f32 + step as f32;
            e.obs.extend([v, -v]);
            e.state.push(v);
            e.avail.extend([1, 1, 0, 1, 0, 1]);
            if step < t {
                e.actions.extend([step as u32 % 3, 2]);
                e.rewards.push(v);
            }
        }
        e
    }

    /// Two episodes of 2 and 3 steps cut to 3: time-major, the shorter's last step padded and
    /// masked, `terminated` only at a terminated episode's last step.
    #[test]
    fn a_batch_is_time_major_padded_and_masked() {
        let mut buf = EpisodeBuffer::new(DIMS, 5);
        buf.push(&episode(1, 2, true)).unwrap();
        buf.push(&episode(2, 3, false)).unwrap();
        let mut batch = EpisodeBatch::default();
        buf.gather(&[0, 1], &mut batch);
        assert_eq!((batch.steps, batch.episodes), (3, 2));
        assert_eq!(batch.state, [10.0, 20.0, 11.0, 21.0, 12.0, 22.0, 0.0, 23.0]);
        assert_eq!(batch.obs[..4], [10.0, -10.0, 20.0, -20.0]);
        assert_eq!(batch.rewards, [10.0, 20.0, 11.0, 21.0, 0.0, 22.0]);
        assert_eq!(batch.mask, [true, true, true, true, false, true]);
        assert_eq!(batch.terminated, [false, false, true, false, false, false]);
        assert_eq!(batch.actions[..4], [0, 2, 0, 2]);
        assert_eq!(batch.avail.len(), 4 * 2 * 2 * 3);
    }

    #[test]
    fn the_ring_overwrites_the_oldest_and_round_trips() {
        let mut buf = EpisodeBuffer::new(DIMS, 2);
        for id in 1..=3 {
            buf.push(&episode(id, id as usize, false)).unwrap();
        }
        assert_eq!((buf.len(), buf.next()), (2, 1));
        let mut batch = EpisodeBatch::default();
        buf.gather(&[0], &mut batch);
        assert_eq!(batch.state, [30.0, 31.0, 32.0, 33.0]);
        // The latest episodes, oldest first: episode 2 (in slot 1), then episode 3, padded.
        buf.latest(&mut batch).unwrap();
        assert_eq!(batch.state, [20.0, 30.0, 21.0, 31.0, 22.0, 32.0, 0.0, 33.0]);
        assert!(EpisodeBuffer::new(DIMS, 2).latest(&mut batch).is_err());
        // Too long, or of another width, is refused.
        assert!(buf.push(&episode(4, 5, false)).is_err());
        let mut short = episode(4, 2, false);
        short.obs.pop();
        assert!(buf.push(&short).is_err());
        // An action beyond the env's is refused too (a corrupt checkpoint's running episode).
        let mut beyond = episode(4, 2, false);
        assert!(beyond.fits(&DIMS));
        beyond.actions[0] = 3;
        assert!(!beyond.fits(&DIMS) && buf.push(&beyond).is_err());

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.safetensors");
        buf.save(&path).unwrap();
        let back = EpisodeBuffer::load(DIMS, 2, &path, buf.next()).unwrap();
        let mut again = EpisodeBatch::default();
        back.gather(&[0, 1], &mut again);
        buf.gather(&[0, 1], &mut batch);
        assert_eq!(
            (&again.obs, &again.actions, &again.mask),
            (&batch.obs, &batch.actions, &batch.mask)
        );
        assert!(EpisodeBuffer::load(DIMS, 1, &path, 0).is_err());
        let other = EpisodeDims { obs: 2, ..DIMS };
        assert!(EpisodeBuffer::load(other, 2, &path, 1).is_err());
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        assert!(back.sample(3, &mut rng, &mut again).is_err());
        back.sample(2, &mut rng, &mut again).unwrap();
        assert_eq!(again.episodes, 2);
    }

    use rand::SeedableRng;

    /// An env without an episode limit has no length to pad to: refused with its id.
    #[test]
    fn an_env_without_an_episode_limit_is_refused() {
        let mut spec = madt_envs::make_env("smac:3m").unwrap().spec().clone();
        let layout = crate::qmix::layout_for(&spec, true, true).unwrap();
        assert_eq!(
            EpisodeDims::of(&layout, &spec).unwrap().limit,
            spec.episode_limit
        );
        spec.episode_limit = 0;
        let e = EpisodeDims::of(&layout, &spec).unwrap_err();
        assert!(
            format!("{e:#}").contains("smac:3m: episode_limit 0"),
            "{e:#}"
        );
    }
}
