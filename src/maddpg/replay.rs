//! The replay buffer: a ring of transitions (every agent's observation, the state, the joint
//! action, the reward, whether the episode terminated, and the observations and state after
//! the step), sampled uniformly.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rand::Rng;

/// Sizes of one transition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct TransitionDims {
    /// Every agent's observation, `N * obs_dim`.
    pub obs: usize,
    /// The critic's state.
    pub state: usize,
    /// The joint action, `N * act_dim`.
    pub action: usize,
}

/// The ring.
#[derive(Debug, Clone)]
pub(crate) struct ReplayBuffer {
    dims: TransitionDims,
    capacity: usize,
    len: usize,
    /// Where the next transition goes.
    next: usize,
    obs: Vec<f32>,
    state: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    terminated: Vec<bool>,
    next_obs: Vec<f32>,
    next_state: Vec<f32>,
}

/// One transition, as [`ReplayBuffer::push`] takes it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Transition<'a> {
    pub obs: &'a [f32],
    pub state: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    /// The episode ended by the task's rules: no bootstrap (truncation bootstraps).
    pub terminated: bool,
    pub next_obs: &'a [f32],
    pub next_state: &'a [f32],
}

/// A sampled batch, each field `[B, width]`.
#[derive(Debug, Clone, Default)]
pub(crate) struct Batch {
    pub obs: Vec<f32>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub terminated: Vec<bool>,
    pub next_obs: Vec<f32>,
    pub next_state: Vec<f32>,
}

impl ReplayBuffer {
    /// An empty ring of `capacity` transitions (its storage grows as it fills).
    pub(crate) fn new(dims: TransitionDims, capacity: usize) -> Self {
        Self {
            dims,
            capacity,
            len: 0,
            next: 0,
            obs: Vec::new(),
            state: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            terminated: Vec::new(),
            next_obs: Vec::new(),
            next_state: Vec::new(),
        }
    }

    /// Transitions held.
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// Adds `t`, over the oldest once full.
    pub(crate) fn push(&mut self, t: &Transition<'_>) -> anyhow::Result<()> {
        let d = self.dims;
        anyhow::ensure!(
            [t.obs.len(), t.state.len(), t.action.len()] == [d.obs, d.state, d.action]
                && [t.next_obs.len(), t.next_state.len()] == [d.obs, d.state],
            "a transition of {} + {} observation, {} + {} state and {} action values for {d:?}",
            t.obs.len(),
            t.next_obs.len(),
            t.state.len(),
            t.next_state.len(),
            t.action.len()
        );
        fn put<T: Copy>(v: &mut Vec<T>, at: usize, width: usize, row: &[T]) {
            if v.len() <= at * width {
                v.extend_from_slice(row);
            } else {
                v[at * width..(at + 1) * width].copy_from_slice(row);
            }
        }
        let at = self.next;
        put(&mut self.obs, at, d.obs, t.obs);
        put(&mut self.state, at, d.state, t.state);
        put(&mut self.action, at, d.action, t.action);
        put(&mut self.reward, at, 1, &[t.reward]);
        put(&mut self.terminated, at, 1, &[t.terminated]);
        put(&mut self.next_obs, at, d.obs, t.next_obs);
        put(&mut self.next_state, at, d.state, t.next_state);
        self.next = (at + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        Ok(())
    }

    /// Where the next transition goes (the oldest, once full).
    pub(crate) fn next(&self) -> usize {
        self.next
    }

    /// Writes the transitions held, in their slots, to `path` (safetensors: `obs`, `state`,
    /// `action`, `reward`, `terminated` as u8, `next_obs`, `next_state`, one row each).
    pub(crate) fn save(&self, path: &Path) -> anyhow::Result<()> {
        let (d, rows) = (self.dims, self.len);
        let cpu = &Device::Cpu;
        let terminated: Vec<u8> = self.terminated.iter().map(|&t| u8::from(t)).collect();
        let mut tensors = HashMap::new();
        for (name, values, width) in [
            ("obs", &self.obs, d.obs),
            ("state", &self.state, d.state),
            ("action", &self.action, d.action),
            ("reward", &self.reward, 1),
            ("next_obs", &self.next_obs, d.obs),
            ("next_state", &self.next_state, d.state),
        ] {
            tensors.insert(
                name.to_owned(),
                Tensor::from_slice(values, (rows, width), cpu)?,
            );
        }
        tensors.insert(
            "terminated".to_owned(),
            Tensor::from_vec(terminated, (rows, 1), cpu)?,
        );
        candle_core::safetensors::save(&tensors, path)?;
        Ok(())
    }

    /// The buffer [`save`](Self::save) wrote to `path`, with `next` its next slot; refuses
    /// transitions of other sizes, more than `capacity` of them, or a slot that does not fit.
    pub(crate) fn load(
        dims: TransitionDims,
        capacity: usize,
        path: &Path,
        next: usize,
    ) -> anyhow::Result<Self> {
        let file = crate::run_dir::RingTensors::load(
            path,
            7,
            "reward",
            (capacity, next),
            "a replay buffer",
        )?;
        let rows = file.rows();
        let floats = |name: &str, width: usize| -> anyhow::Result<Vec<f32>> {
            Ok(file.read(name, width)?.to_vec1::<f32>()?)
        };
        let terminated = file.read("terminated", 1)?.to_vec1::<u8>()?;
        Ok(Self {
            dims,
            capacity,
            len: rows,
            next,
            obs: floats("obs", dims.obs)?,
            state: floats("state", dims.state)?,
            action: floats("action", dims.action)?,
            reward: floats("reward", 1)?,
            terminated: terminated.into_iter().map(|t| t != 0).collect(),
            next_obs: floats("next_obs", dims.obs)?,
            next_state: floats("next_state", dims.state)?,
        })
    }

    /// `b` transitions drawn uniformly with replacement into `batch`.
    pub(crate) fn sample(
        &self,
        b: usize,
        rng: &mut dyn rand::RngCore,
        batch: &mut Batch,
    ) -> anyhow::Result<()> {
        anyhow::ensure!(self.len > 0, "an empty replay buffer has nothing to sample");
        let d = self.dims;
        let idx: Vec<usize> = (0..b).map(|_| rng.random_range(0..self.len)).collect();
        fn take<T: Copy>(out: &mut Vec<T>, src: &[T], idx: &[usize], width: usize) {
            out.clear();
            for &i in idx {
                out.extend_from_slice(&src[i * width..(i + 1) * width]);
            }
        }
        take(&mut batch.obs, &self.obs, &idx, d.obs);
        take(&mut batch.state, &self.state, &idx, d.state);
        take(&mut batch.action, &self.action, &idx, d.action);
        take(&mut batch.reward, &self.reward, &idx, 1);
        take(&mut batch.terminated, &self.terminated, &idx, 1);
        take(&mut batch.next_obs, &self.next_obs, &idx, d.obs);
        take(&mut batch.next_state, &self.next_state, &idx, d.state);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    /// A full ring overwrites its oldest transitions and samples only what it holds.
    #[test]
    fn the_ring_overwrites_its_oldest_and_samples_what_it_holds() {
        let dims = TransitionDims {
            obs: 2,
            state: 1,
            action: 1,
        };
        let mut ring = ReplayBuffer::new(dims, 3);
        for k in 0..5 {
            let x = k as f32;
            ring.push(&Transition {
                obs: &[x, x],
                state: &[x],
                action: &[x],
                reward: x,
                terminated: k == 4,
                next_obs: &[x + 1.0, x + 1.0],
                next_state: &[x + 1.0],
            })
            .unwrap();
        }
        assert_eq!(ring.len(), 3);
        let mut batch = Batch::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let empty = ReplayBuffer::new(dims, 3);
        assert!(empty.sample(1, &mut rng, &mut batch).is_err());
        ring.sample(200, &mut rng, &mut batch).unwrap();
        let mut seen: Vec<u32> = batch.reward.iter().map(|r| *r as u32).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen, [2, 3, 4], "transitions 0 and 1 were overwritten");
        for (i, r) in batch.reward.iter().enumerate() {
            assert_eq!(batch.obs[2 * i], *r);
            assert_eq!(batch.next_state[i], r + 1.0);
            assert_eq!(batch.terminated[i], *r == 4.0);
        }
        let bad = Transition {
            obs: &[0.0],
            ..Transition {
                obs: &[],
                state: &[0.0],
                action: &[0.0],
                reward: 0.0,
                terminated: false,
                next_obs: &[0.0, 0.0],
                next_state: &[0.0],
            }
        };
        assert!(ring.push(&bad).is_err());
    }

    /// A saved ring comes back whole: the same draws, and the same slot overwritten next.
    #[test]
    fn a_saved_ring_samples_and_fills_as_the_original() {
        let dims = TransitionDims {
            obs: 2,
            state: 1,
            action: 1,
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.safetensors");
        let push = |ring: &mut ReplayBuffer, k: usize| {
            let x = k as f32;
            ring.push(&Transition {
                obs: &[x, -x],
                state: &[x],
                action: &[0.5 * x],
                reward: x,
                terminated: k.is_multiple_of(3),
                next_obs: &[x + 1.0, x],
                next_state: &[x + 1.0],
            })
            .unwrap();
        };
        for held in [2, 7] {
            let mut ring = ReplayBuffer::new(dims, 4);
            (0..held).for_each(|k| push(&mut ring, k));
            ring.save(&path).unwrap();
            let mut back = ReplayBuffer::load(dims, 4, &path, ring.next()).unwrap();
            for r in [&mut ring, &mut back] {
                push(r, 100);
            }
            let (mut a, mut b) = (Batch::default(), Batch::default());
            let mut rng = rand::rngs::StdRng::seed_from_u64(3);
            ring.sample(64, &mut rng, &mut a).unwrap();
            let mut rng = rand::rngs::StdRng::seed_from_u64(3);
            back.sample(64, &mut rng, &mut b).unwrap();
            assert_eq!(
                (a.obs, a.reward, a.terminated),
                (b.obs, b.reward, b.terminated)
            );
            assert_eq!((a.next_state, a.action), (b.next_state, b.action));
            // Another buffer's sizes or slot are refused.
            let other = TransitionDims { obs: 3, ..dims };
            assert!(ReplayBuffer::load(other, 4, &path, ring.next()).is_err());
            assert!(ReplayBuffer::load(dims, 1, &path, 0).is_err());
        }
    }
}
