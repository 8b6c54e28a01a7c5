//! One QMIX gradient step on a batch of whole episodes (pymarl's `QLearner.train`):
//!
//! 1. the agents' network over every step of the batch, from each episode's start (and the
//!    target network the same), `Q_i(tau_t, .)` for `t = 0..=T`;
//! 2. each agent's target value at `t + 1`: the target network's value of the online
//!    network's greedy available action (`double_q`), or the target's own best;
//! 3. the TD target `y_t = r_t + gamma (1 - terminated_t) Q_tot'(q'_{t+1}, s_{t+1})` through
//!    the target mixer, and the loss `sum_t mask_t (Q_tot(q_t, s_t) - y_t)^2 / sum mask`;
//! 4. its gradient through the mixer into the chosen actions' values and through time into
//!    the agents' network, one Adam step over both, the global norm clipped.
//!
//! The targets are copies that [`Learner::update_targets`] refreshes.

use madt_model::FlatAdamW;
use madt_model::kernels::{GruNet, GruNetTape, fused_gru_net};

use super::networks::{InputLayout, Mixer, MixerTape, greedy};
use super::replay::EpisodeBatch;

/// The networks, their targets, the optimiser and the buffers a step reuses.
pub(crate) struct Learner {
    pub agent: GruNet,
    pub target_agent: GruNet,
    pub mixer: Mixer,
    pub target_mixer: Mixer,
    pub opt: FlatAdamW,
    pub layout: InputLayout,
    tape: GruNetTape,
    target_tape: GruNetTape,
    mixer_tape: MixerTape,
    target_mixer_tape: MixerTape,
    inputs: Vec<f32>,
    q: Vec<f32>,
    target_q: Vec<f32>,
    chosen: Vec<f32>,
    next_values: Vec<f32>,
    greedy_next: Vec<u32>,
    q_tot: Vec<f32>,
    target_q_tot: Vec<f32>,
    d_q_tot: Vec<f32>,
    d_chosen: Vec<f32>,
    d_q: Vec<f32>,
    agent_grads: Vec<f32>,
    mixer_grads: Vec<f32>,
    /// Rows through the agents' network (each once online, trained, and once through the
    /// target) and through the mixers, over every step so far: what a step's FLOPs are
    /// counted from.
    pub rows: TrainedRows,
}

/// Rows the TD steps put through the networks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TrainedRows {
    /// Agent-steps through the agents' network (and its target).
    pub agent: u64,
    /// Team steps through the mixer (and its target).
    pub mixer: u64,
}

/// What a TD step needs of its learner's config.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Td {
    /// Discount.
    pub gamma: f32,
    /// The target's action is the online network's greedy one.
    pub double_q: bool,
    /// Adam's rate.
    pub lr: f64,
}

/// What a step measured (pymarl's `loss`, `q_taken_mean`, `target_mean`, `grad_norm`).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct StepStats {
    pub loss: f64,
    pub q_taken_mean: f64,
    pub target_mean: f64,
    pub grad_norm: f64,
}

/// epymarl's Adam (torch's defaults, no weight decay), the global gradient norm clipped at
/// `grad_norm_clip`.
pub(crate) fn epymarl_adam(grad_norm_clip: f64) -> madt_model::AdamWConfig {
    madt_model::AdamWConfig {
        weight_decay: 0.0,
        max_grad_norm: Some(grad_norm_clip),
        beta2: 0.999,
        eps: 1e-8,
        ..madt_model::AdamWConfig::default()
    }
}

impl Learner {
    pub(crate) fn new(
        agent: GruNet,
        mixer: Mixer,
        layout: InputLayout,
        adam: &madt_model::AdamWConfig,
    ) -> anyhow::Result<Self> {
        let n_params = agent.n_params() + mixer.n_params();
        Ok(Self {
            opt: FlatAdamW::new(n_params, Vec::new(), adam.clone())?,
            agent_grads: vec![0.0; agent.n_params()],
            mixer_grads: vec![0.0; mixer.n_params()],
            target_agent: agent.clone(),
            target_mixer: mixer.clone(),
            agent,
            mixer,
            layout,
            tape: GruNetTape::default(),
            target_tape: GruNetTape::default(),
            mixer_tape: MixerTape::default(),
            target_mixer_tape: MixerTape::default(),
            inputs: Vec::new(),
            q: Vec::new(),
            target_q: Vec::new(),
            chosen: Vec::new(),
            next_values: Vec::new(),
            greedy_next: Vec::new(),
            q_tot: Vec::new(),
            target_q_tot: Vec::new(),
            d_q_tot: Vec::new(),
            d_chosen: Vec::new(),
            d_q: Vec::new(),
            rows: TrainedRows::default(),
        })
    }

    /// Fresh networks for agents laid out as `layout` and a state of `state_dim`: the agents'
    /// `rnn_hidden_dim` wide, the mixer `mixing_embed_dim` with hypernetworks
    /// `hypernet_embed` wide, drawn from `seed`; Adam (epymarl's) clipped at `grad_norm_clip`.
    pub(crate) fn fresh(
        layout: InputLayout,
        state_dim: usize,
        (rnn_hidden_dim, mixing_embed_dim, hypernet_embed): (usize, usize, usize),
        grad_norm_clip: f64,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let mut agent = fused_gru_net(layout.width(), rnn_hidden_dim, layout.n_actions)?;
        agent.init(madt_envs::seed::derive_seed(seed, 0xA6, 0), 1.0);
        let mixer = Mixer::new(
            layout.n_agents,
            state_dim,
            mixing_embed_dim,
            hypernet_embed,
            madt_envs::seed::derive_seed(seed, 0x313, 0),
        )?;
        Self::new(agent, mixer, layout, &epymarl_adam(grad_norm_clip))
    }

    /// The targets become copies of the online networks.
    pub(crate) fn update_targets(&mut self) {
        self.target_agent.clone_from(&self.agent);
        self.target_mixer.clone_from(&self.mixer);
    }

    /// One gradient step on `batch` (see the module's docs).
    /// The greedy action at `t + 1` is among those `batch.avail` allows there: a caller that
    /// allows fewer than the env (batch-constrained Q-learning) narrows them in the batch.
    pub(crate) fn step(&mut self, batch: &EpisodeBatch, c: &Td) -> anyhow::Result<StepStats> {
        let l = self.layout;
        let (n, a, s) = (l.n_agents, l.n_actions, self.mixer.state_dim());
        let (t_len, b) = (batch.steps, batch.episodes);
        let rows = b * n;
        let cells = (t_len + 1) * rows;
        let h0 = vec![0f32; rows * self.agent.hidden()];
        let mut starts = vec![false; cells];
        starts[..rows].fill(true);

        // 1. Every step's values, online and target.
        l.batch_inputs(batch, &mut self.inputs);
        self.q.resize(cells * a, 0.0);
        self.target_q.resize(cells * a, 0.0);
        self.agent
            .forward(&self.inputs, &h0, &starts, &mut self.tape, &mut self.q)?;
        self.target_agent.forward(
            &self.inputs,
            &h0,
            &starts,
            &mut self.target_tape,
            &mut self.target_q,
        )?;

        // 2. The chosen actions' values at t and the targets' at t + 1.
        let steps_rows = t_len * rows;
        self.chosen.clear();
        for (k, &act) in batch.actions.iter().enumerate() {
            self.chosen.push(self.q[k * a + act as usize]);
        }
        let next = rows * a..cells * a;
        let next_avail = &batch.avail[rows * a..];
        if c.double_q {
            greedy(&self.q[next.clone()], next_avail, a, &mut self.greedy_next);
        } else {
            greedy(
                &self.target_q[next.clone()],
                next_avail,
                a,
                &mut self.greedy_next,
            );
        }
        self.next_values.clear();
        let target_next = &self.target_q[next];
        for (k, &act) in self.greedy_next.iter().enumerate() {
            self.next_values.push(target_next[k * a + act as usize]);
        }

        // 3. The TD targets and the loss over the steps played.
        let t_rows = t_len * b;
        self.q_tot.resize(t_rows, 0.0);
        self.target_q_tot.resize(t_rows, 0.0);
        self.mixer.forward(
            &self.chosen,
            &batch.state[..t_rows * s],
            &mut self.mixer_tape,
            &mut self.q_tot,
        )?;
        self.target_mixer.forward(
            &self.next_values,
            &batch.state[b * s..],
            &mut self.target_mixer_tape,
            &mut self.target_q_tot,
        )?;
        let played = batch.mask.iter().filter(|m| **m).count().max(1) as f64;
        let (mut loss, mut q_taken, mut target_sum) = (0.0, 0.0, 0.0);
        self.d_q_tot.clear();
        for k in 0..t_rows {
            let go_on = if batch.terminated[k] { 0.0 } else { c.gamma };
            let y = batch.rewards[k] + go_on * self.target_q_tot[k];
            let td = if batch.mask[k] {
                self.q_tot[k] - y
            } else {
                0.0
            };
            if batch.mask[k] {
                loss += f64::from(td * td);
                q_taken += f64::from(self.q_tot[k]);
                target_sum += f64::from(y);
            }
            self.d_q_tot.push((2.0 * f64::from(td) / played) as f32);
        }
        let loss = loss / played;
        anyhow::ensure!(loss.is_finite(), "the TD loss is {loss}: lower lr");

        // 4. Back through the mixer and the agents' network, one step over both.
        self.d_chosen.resize(steps_rows, 0.0);
        self.mixer.backward(
            &mut self.mixer_tape,
            &self.d_q_tot,
            &mut self.mixer_grads,
            &mut self.d_chosen,
        )?;
        self.d_q.clear();
        self.d_q.resize(cells * a, 0.0);
        for (k, &act) in batch.actions.iter().enumerate() {
            self.d_q[k * a + act as usize] = self.d_chosen[k];
        }
        self.agent
            .backward(&mut self.tape, &self.d_q, &mut self.agent_grads)?;
        let grads: Vec<&[f32]> = self
            .agent
            .split_grads(&self.agent_grads)
            .into_iter()
            .chain(self.mixer.split_grads(&self.mixer_grads))
            .collect();
        let mut params: Vec<&mut [f32]> = self
            .agent
            .parts_mut()
            .into_iter()
            .chain(self.mixer.params_mut())
            .collect();
        let step = self.opt.step_parts(&mut params, &grads, c.lr)?;
        self.rows.agent += cells as u64;
        self.rows.mixer += t_rows as u64;
        Ok(StepStats {
            loss,
            q_taken_mean: q_taken / played,
            target_mean: target_sum / played,
            grad_norm: step.grad_norm,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qmix::replay::{Episode, EpisodeBuffer, EpisodeDims};

    const LAYOUT: InputLayout = InputLayout {
        n_agents: 2,
        obs_dim: 2,
        n_actions: 3,
        last_action: true,
        agent_id: true,
    };

    fn learner() -> Learner {
        let mut agent = fused_gru_net(LAYOUT.width(), 8, 3).unwrap();
        agent.init(3, 1.0);
        let mixer = Mixer::new(2, 1, 4, 5, 4).unwrap();
        Learner::new(agent, mixer, LAYOUT, &Default::default()).unwrap()
    }

    fn config(double_q: bool) -> Td {
        Td {
            gamma: 0.9,
            double_q,
            lr: 5e-4,
        }
    }

    /// A batch of two episodes (3 steps terminated, 2 steps truncated), every action
    /// available but action 2 at odd steps.
    fn batch() -> EpisodeBatch {
        let dims = EpisodeDims {
            agents: 2,
            obs: 2,
            state: 1,
            actions: 3,
            limit: 4,
        };
        let mut buf = EpisodeBuffer::new(dims, 4);
        for (t_len, terminated) in [(3usize, true), (2, false)] {
            let mut e = Episode {
                terminated,
                ..Default::default()
            };
            for t in 0..=t_len {
                let v = t as f32 * 0.5 - 0.3 * t_len as f32;
                e.obs.extend([v, 1.0 - v, -v, 0.5]);
                e.state.push(v * 2.0);
                let odd = u8::from(t % 2 == 0);
                e.avail.extend([1, 1, odd, 1, 1, odd]);
                if t < t_len {
                    e.actions.extend([t as u32 % 2, 1]);
                    e.rewards.push(1.0 - t as f32 * 0.25);
                }
            }
            buf.push(&e).unwrap();
        }
        let mut batch = EpisodeBatch::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        buf.sample(2, &mut rng, &mut batch).unwrap();
        batch
    }

    /// The loss the step reports, recomputed from the networks' outputs one row at a time by
    /// the formulas of the module's docs (pymarl's): the double-Q argmax over the online
    /// values at t + 1 among the available actions, the target's value of it, the target
    /// mixer, no bootstrap past a terminated step, the mean over the steps played.
    #[test]
    fn the_td_target_is_pymarls() {
        for double_q in [true, false] {
            let mut l = learner();
            // Targets that differ from the online networks, so that the choice matters.
            let mut other = learner();
            other.agent.init(9, 1.0);
            l.target_agent = other.agent.clone();
            l.target_mixer = Mixer::new(2, 1, 4, 5, 8).unwrap();
            let batch = batch();
            let c = config(double_q);
            let (b, n, a) = (batch.episodes, 2, 3);
            let rows = b * n;
            // The networks' outputs before the step moves them.
            LAYOUT.batch_inputs(&batch, &mut l.inputs);
            let cells = (batch.steps + 1) * rows;
            let mut starts = vec![false; cells];
            starts[..rows].fill(true);
            let h0 = vec![0.0; rows * 8];
            let (mut q, mut tq) = (vec![0.0; cells * a], vec![0.0; cells * a]);
            l.agent
                .forward(&l.inputs, &h0, &starts, &mut GruNetTape::default(), &mut q)
                .unwrap();
            l.target_agent
                .forward(&l.inputs, &h0, &starts, &mut GruNetTape::default(), &mut tq)
                .unwrap();
            let mix = |m: &Mixer, qs: &[f32], s: f32| {
                let mut out = [0.0];
                m.forward(qs, &[s], &mut MixerTape::default(), &mut out)
                    .unwrap();
                f64::from(out[0])
            };
            let (mut sum, mut played) = (0.0, 0.0);
            for t in 0..batch.steps {
                for e in 0..b {
                    let k = t * b + e;
                    if !batch.mask[k] {
                        continue;
                    }
                    let mut chosen = [0.0f32; 2];
                    let mut next = [0.0f32; 2];
                    for j in 0..n {
                        let row = (t * b + e) * n + j;
                        chosen[j] = q[row * a + batch.actions[row] as usize];
                        let nrow = ((t + 1) * b + e) * n + j;
                        let pick = if double_q { &q } else { &tq };
                        let best = (0..a)
                            .filter(|&x| batch.avail[nrow * a + x] != 0)
                            .max_by(|&x, &y| {
                                pick[nrow * a + x]
                                    .total_cmp(&pick[nrow * a + y])
                                    .then(y.cmp(&x))
                            })
                            .unwrap();
                        next[j] = tq[nrow * a + best];
                    }
                    let go_on = if batch.terminated[k] { 0.0 } else { 0.9 };
                    let y = f64::from(batch.rewards[k])
                        + go_on * mix(&l.target_mixer, &next, batch.state[(t + 1) * b + e]);
                    let td = mix(&l.mixer, &chosen, batch.state[t * b + e]) - y;
                    sum += td * td;
                    played += 1.0;
                }
            }
            assert_eq!(played, 5.0);
            let stats = l.step(&batch, &c).unwrap();
            let want = sum / played;
            assert!(
                (stats.loss - want).abs() <= 1e-5 * want.max(1.0),
                "double_q {double_q}: step's loss {} vs by hand {want}",
                stats.loss
            );
        }
    }

    /// A fresh learner with `l`'s networks and targets (and a fresh optimiser).
    fn copy_of(l: &Learner) -> Learner {
        let mut m = learner();
        m.agent.clone_from(&l.agent);
        m.mixer.clone_from(&l.mixer);
        m.target_agent.clone_from(&l.target_agent);
        m.target_mixer.clone_from(&l.target_mixer);
        m
    }

    /// The step's gradient against central differences of its loss in a few of the agents'
    /// network's and the mixer's parameters, the targets held fixed. Every loss comes from a
    /// copy of the same networks, each stepped once with a learning rate too small to move
    /// anything (the step reports the loss before it moves). The forwards are f32: each
    /// loss (~8 here) is off by a few of its ulps, at most ~8 eps loss, so a difference
    /// quotient with h = 1e-3 by up to `8 eps loss / h` (~7e-3; the largest seen is 7e-4).
    #[test]
    fn the_step_descends_the_td_loss_gradient() {
        let batch = batch();
        let c = Td {
            lr: 1e-30,
            ..config(true)
        };
        let mut l = learner();
        let mut other = learner();
        other.agent.init(5, 1.0);
        l.target_agent = other.agent;
        let mut base = copy_of(&l);
        let loss = base.step(&batch, &c).unwrap().loss;
        let h = 1e-3f32;
        let round_off = 8.0 * f64::from(f32::EPSILON) * loss / f64::from(h);
        let close = |fd: f64, g: f64, what: String| {
            assert!(
                (fd - g).abs() <= round_off + 1e-3 * g.abs(),
                "{what}: analytic {g}, finite differences {fd}"
            );
        };
        let mut checked = 0;
        for (part, k) in [
            (0usize, 3usize),
            (0, 40),
            (1, 17),
            (1, 200),
            (2, 5),
            (2, 70),
        ] {
            let at = |d: f32| {
                let mut m = copy_of(&l);
                m.agent.parts_mut()[part][k] += d;
                m.step(&batch, &c).unwrap().loss
            };
            let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let g = f64::from(base.agent.split_grads(&base.agent_grads)[part][k]);
            checked += usize::from(g != 0.0);
            close(fd, g, format!("agent part {part} [{k}]"));
        }
        assert!(
            checked >= 2,
            "only {checked} of the agent's gradients probed are not 0"
        );
        let last = l.mixer.params()[3].len() - 1;
        for (part, k) in [(0usize, 4usize), (1, 7), (2, 1), (3, 2), (3, last)] {
            let at = |d: f32| {
                let mut m = copy_of(&l);
                m.mixer.params_mut()[part][k] += d;
                m.step(&batch, &c).unwrap().loss
            };
            let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let g = f64::from(base.mixer.split_grads(&base.mixer_grads)[part][k]);
            close(fd, g, format!("mixer part {part} [{k}]"));
        }
    }

    use rand::SeedableRng;
}
