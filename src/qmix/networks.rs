//! QMIX's networks (Rashid et al., 2018): one recurrent Q network the agents share (their
//! observation, last action and one-hot id in, a Q value per action out; the engine's
//! [`GruNet`](madt_model::kernels::GruNet)), and the mixer that adds their chosen actions'
//! values up into the team's, monotonic in each by construction:
//!
//! `Q_tot(q, s) = w2(s) . elu(q W1(s) + b1(s)) + V(s)`, with `W1 = |hyper_w1(s)|` `[N, E]`,
//! `w2 = |hyper_w2(s)|` `[E]`, `b1 = hyper_b1(s)` `[E]` and `V` a two-layer MLP of the state
//! (pymarl's `QMixer` with `hypernet_layers = 2`). The absolute values make every `dQ_tot /
//! dq_i >= 0`, so each agent's greedy action is the team's (the IGM property).

use std::path::Path;

use madt_model::kernels::{FusedMlp, MlpTape, fused_mlp, he_std};

use super::replay::EpisodeBatch;
use crate::mappo::{NamedTensor, layout_of, load_tensors, mlp_tensors, save_tensors};

/// What an agent's Q network reads: its observation, then (as configured) its previous
/// action one-hot (zeros at an episode's first step) and its one-hot id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct InputLayout {
    pub n_agents: usize,
    pub obs_dim: usize,
    pub n_actions: usize,
    pub last_action: bool,
    pub agent_id: bool,
}

impl InputLayout {
    /// Input width.
    pub(crate) fn width(&self) -> usize {
        self.obs_dim
            + if self.last_action { self.n_actions } else { 0 }
            + if self.agent_id { self.n_agents } else { 0 }
    }

    /// Appends every agent's input row for one step to `out`: `obs` `[N, obs_dim]`, `last`
    /// each agent's previous action (`None` at an episode's first step or past its end).
    pub(crate) fn push(&self, obs: &[f32], last: Option<&[u32]>, out: &mut Vec<f32>) {
        for j in 0..self.n_agents {
            out.extend_from_slice(&obs[j * self.obs_dim..(j + 1) * self.obs_dim]);
            if self.last_action {
                let at = out.len();
                out.resize(at + self.n_actions, 0.0);
                if let Some(last) = last {
                    out[at + last[j] as usize] = 1.0;
                }
            }
            if self.agent_id {
                let at = out.len();
                out.resize(at + self.n_agents, 0.0);
                out[at + j] = 1.0;
            }
        }
    }

    /// [`push`](Self::push)'s rows of an absent step (a padded episode's): zeros.
    pub(crate) fn push_zeros(&self, out: &mut Vec<f32>) {
        out.resize(out.len() + self.n_agents * self.width(), 0.0);
    }

    /// The agents' inputs over `batch` into `out`, `[T + 1, B * N, in]`: each step's
    /// observation, the action before it (none at the first step and past an episode's end)
    /// and the id.
    pub(crate) fn batch_inputs(&self, batch: &EpisodeBatch, out: &mut Vec<f32>) {
        let (n, o, b) = (self.n_agents, self.obs_dim, batch.episodes);
        out.clear();
        for t in 0..=batch.steps {
            for e in 0..b {
                // Step t exists when the episode played step t - 1 (or t = 0).
                let exists = t == 0 || batch.mask[(t - 1) * b + e];
                if !exists {
                    self.push_zeros(out);
                    continue;
                }
                let obs = &batch.obs[(t * b + e) * n * o..][..n * o];
                let last = (t > 0).then(|| &batch.actions[((t - 1) * b + e) * n..][..n]);
                self.push(obs, last, out);
            }
        }
    }
}

/// The greedy available action of each row of `q` `[rows, A]` under `avail` `[rows, A]` (the
/// first of equal values; action 0 for a row with none available, whose value is masked).
pub(crate) fn greedy(q: &[f32], avail: &[u8], a: usize, out: &mut Vec<u32>) {
    out.clear();
    for (row, mask) in q.chunks_exact(a).zip(avail.chunks_exact(a)) {
        let mut best = None::<(usize, f32)>;
        for (k, (&v, &ok)) in row.iter().zip(mask).enumerate() {
            if ok != 0 && best.is_none_or(|(_, b)| v > b) {
                best = Some((k, v));
            }
        }
        out.push(best.map_or(0, |(k, _)| k as u32));
    }
}

/// The monotonic mixer.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Mixer {
    /// `state -> hypernet_embed -> N * E`: `W1` before its absolute value.
    hyper_w1: FusedMlp,
    /// `state -> hypernet_embed -> E`: `w2` before its absolute value.
    hyper_w2: FusedMlp,
    /// `state -> E`: `b1`.
    hyper_b1: FusedMlp,
    /// `state -> E -> 1`: the state's value `V`.
    v: FusedMlp,
    n_agents: usize,
    embed: usize,
}

/// What the mixer's forward keeps for its backward.
#[derive(Debug, Clone, Default)]
pub(crate) struct MixerTape {
    w1: MlpTape,
    w2: MlpTape,
    b1: MlpTape,
    v: MlpTape,
    /// The hypernetworks' outputs, `[rows, N * E]`, `[rows, E]`, `[rows, E]`, `[rows]`.
    raw_w1: Vec<f32>,
    raw_w2: Vec<f32>,
    b1_out: Vec<f32>,
    v_out: Vec<f32>,
    /// The agents' values, `[rows, N]`, and the hidden layer after the ELU, `[rows, E]`.
    qs: Vec<f32>,
    hidden: Vec<f32>,
    d_w1: Vec<f32>,
    d_w2: Vec<f32>,
    d_b1: Vec<f32>,
    d_v: Vec<f32>,
}

fn elu(x: f32) -> f32 {
    if x > 0.0 { x } else { x.exp_m1() }
}

impl Mixer {
    /// A mixer of `n_agents` values under a state of `state_dim`, `embed` wide (its
    /// hypernetworks `hypernet_embed`), its weights drawn from `seed`: He's for the hidden
    /// layers, `1 / sqrt(fan_in)` for the outputs.
    pub(crate) fn new(
        n_agents: usize,
        state_dim: usize,
        embed: usize,
        hypernet_embed: usize,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let mut nets = [
            fused_mlp(&[state_dim, hypernet_embed, n_agents * embed])?,
            fused_mlp(&[state_dim, hypernet_embed, embed])?,
            fused_mlp(&[state_dim, embed])?,
            fused_mlp(&[state_dim, embed, 1])?,
        ];
        for (k, net) in nets.iter_mut().enumerate() {
            let last = net.n_layers() - 1;
            let seed = madt_envs::seed::derive_seed(seed, 0x313, k as u64);
            net.init(seed, |l, fan_in| he_std(l == last, fan_in, 1.0));
        }
        let [hyper_w1, hyper_w2, hyper_b1, v] = nets;
        Ok(Self {
            hyper_w1,
            hyper_w2,
            hyper_b1,
            v,
            n_agents,
            embed,
        })
    }

    fn nets(&self) -> [&FusedMlp; 4] {
        [&self.hyper_w1, &self.hyper_w2, &self.hyper_b1, &self.v]
    }

    /// The state's width.
    pub(crate) fn state_dim(&self) -> usize {
        self.v.in_dim()
    }

    /// Parameters in all.
    pub(crate) fn n_params(&self) -> usize {
        self.nets().iter().map(|n| n.n_params()).sum()
    }

    /// The four hypernetworks' parameters, for the optimiser and the target copies.
    pub(crate) fn params_mut(&mut self) -> [&mut [f32]; 4] {
        [
            self.hyper_w1.params_mut(),
            self.hyper_w2.params_mut(),
            self.hyper_b1.params_mut(),
            self.v.params_mut(),
        ]
    }

    /// The parameters [`params_mut`](Self::params_mut) gives.
    #[cfg(test)]
    pub(crate) fn params(&self) -> [&[f32]; 4] {
        self.nets().map(|n| n.params())
    }

    /// `grads` (as [`backward`](Self::backward) writes them) split as the parameters.
    pub(crate) fn split_grads<'a>(&self, grads: &'a [f32]) -> [&'a [f32]; 4] {
        let mut rest = grads;
        self.nets().map(|n| {
            let (head, tail) = rest.split_at(n.n_params());
            rest = tail;
            head
        })
    }

    /// The team's value of each row: `q_tot [rows]` from the agents' chosen values `qs
    /// [rows, N]` and the states `[rows, state_dim]`.
    pub(crate) fn forward(
        &self,
        qs: &[f32],
        states: &[f32],
        tape: &mut MixerTape,
        q_tot: &mut [f32],
    ) -> anyhow::Result<()> {
        let (n, e) = (self.n_agents, self.embed);
        let rows = q_tot.len();
        anyhow::ensure!(
            qs.len() == rows * n && states.len() == rows * self.v.in_dim(),
            "the mixer of {n} agents and states of {} takes {rows} rows, not {} values and {} \
             state values",
            self.v.in_dim(),
            qs.len(),
            states.len()
        );
        tape.raw_w1.resize(rows * n * e, 0.0);
        tape.raw_w2.resize(rows * e, 0.0);
        tape.b1_out.resize(rows * e, 0.0);
        tape.v_out.resize(rows, 0.0);
        self.hyper_w1
            .forward(states, &mut tape.w1, &mut tape.raw_w1)?;
        self.hyper_w2
            .forward(states, &mut tape.w2, &mut tape.raw_w2)?;
        self.hyper_b1
            .forward(states, &mut tape.b1, &mut tape.b1_out)?;
        self.v.forward(states, &mut tape.v, &mut tape.v_out)?;
        tape.qs.clear();
        tape.qs.extend_from_slice(qs);
        tape.hidden.resize(rows * e, 0.0);
        for r in 0..rows {
            let w1 = &tape.raw_w1[r * n * e..(r + 1) * n * e];
            let hidden = &mut tape.hidden[r * e..(r + 1) * e];
            hidden.copy_from_slice(&tape.b1_out[r * e..(r + 1) * e]);
            for (i, q) in qs[r * n..(r + 1) * n].iter().enumerate() {
                for (h, w) in hidden.iter_mut().zip(&w1[i * e..(i + 1) * e]) {
                    *h += q * w.abs();
                }
            }
            let mut total = tape.v_out[r];
            for (h, w) in hidden.iter_mut().zip(&tape.raw_w2[r * e..(r + 1) * e]) {
                *h = elu(*h);
                total += *h * w.abs();
            }
            q_tot[r] = total;
        }
        Ok(())
    }

    /// From `d_q_tot [rows]`, the parameters' gradient into `grads [n_params]` (overwritten)
    /// and the agents' values' into `d_qs [rows, N]`.
    pub(crate) fn backward(
        &self,
        tape: &mut MixerTape,
        d_q_tot: &[f32],
        grads: &mut [f32],
        d_qs: &mut [f32],
    ) -> anyhow::Result<()> {
        let (n, e) = (self.n_agents, self.embed);
        let rows = d_q_tot.len();
        anyhow::ensure!(
            tape.hidden.len() == rows * e
                && d_qs.len() == rows * n
                && grads.len() == self.n_params(),
            "the mixer's backward needs its forward's {} rows, {} value gradients and {} \
             parameter gradients",
            tape.hidden.len() / e.max(1),
            rows * n,
            self.n_params()
        );
        tape.d_w1.resize(rows * n * e, 0.0);
        tape.d_w2.resize(rows * e, 0.0);
        tape.d_b1.resize(rows * e, 0.0);
        tape.d_v.clear();
        tape.d_v.extend_from_slice(d_q_tot);
        let sign = |w: f32| if w < 0.0 { -1.0 } else { 1.0 };
        for (r, &g) in d_q_tot.iter().enumerate() {
            let hidden = &tape.hidden[r * e..(r + 1) * e];
            let raw_w2 = &tape.raw_w2[r * e..(r + 1) * e];
            let raw_w1 = &tape.raw_w1[r * n * e..(r + 1) * n * e];
            let qs = &tape.qs[r * n..(r + 1) * n];
            let d_pre = &mut tape.d_b1[r * e..(r + 1) * e];
            for k in 0..e {
                tape.d_w2[r * e + k] = g * hidden[k] * sign(raw_w2[k]);
                // elu'(x) = 1 for x > 0, exp(x) = elu(x) + 1 otherwise.
                let slope = if hidden[k] > 0.0 {
                    1.0
                } else {
                    hidden[k] + 1.0
                };
                d_pre[k] = g * raw_w2[k].abs() * slope;
            }
            let d_w1 = &mut tape.d_w1[r * n * e..(r + 1) * n * e];
            for i in 0..n {
                let mut d_q = 0.0;
                for k in 0..e {
                    let w = raw_w1[i * e + k];
                    d_w1[i * e + k] = qs[i] * d_pre[k] * sign(w);
                    d_q += w.abs() * d_pre[k];
                }
                d_qs[r * n + i] = d_q;
            }
        }
        let (g_w1, rest) = grads.split_at_mut(self.hyper_w1.n_params());
        let (g_w2, rest) = rest.split_at_mut(self.hyper_w2.n_params());
        let (g_b1, g_v) = rest.split_at_mut(self.hyper_b1.n_params());
        self.hyper_w1.backward(&mut tape.w1, &tape.d_w1, g_w1)?;
        self.hyper_w2.backward(&mut tape.w2, &tape.d_w2, g_w2)?;
        self.hyper_b1.backward(&mut tape.b1, &tape.d_b1, g_b1)?;
        self.v.backward(&mut tape.v, &tape.d_v, g_v)?;
        Ok(())
    }

    /// The weights as `hyper_w1.l{i}.*`, `hyper_w2.l{i}.*`, `hyper_b1.l0.*` and `v.l{i}.*`.
    fn tensors(&self) -> Vec<NamedTensor<'_>> {
        let mut out = Vec::new();
        for (prefix, net) in ["hyper_w1.", "hyper_w2.", "hyper_b1.", "v."]
            .into_iter()
            .zip(self.nets())
        {
            mlp_tensors(prefix, net, &mut out);
        }
        out
    }

    /// Writes the weights to the safetensors file `path`.
    pub(crate) fn save(&self, path: &Path) -> anyhow::Result<()> {
        save_tensors(self.tensors(), &[], path)
    }

    /// Reads what [`save`](Self::save) wrote, refusing another mixer's.
    pub(crate) fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        let layout = layout_of(&self.tensors());
        load_tensors(&layout, self.params_mut().into(), &mut [], path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mixer() -> Mixer {
        Mixer::new(3, 4, 5, 6, 11).unwrap()
    }

    fn rows() -> (Vec<f32>, Vec<f32>) {
        let qs = (0..2 * 3).map(|i| (i as f32 * 0.7).sin() * 2.0).collect();
        let states = (0..2 * 4).map(|i| (i as f32 * 1.3).cos()).collect();
        (qs, states)
    }

    fn q_tot(m: &Mixer, qs: &[f32], states: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; states.len() / m.state_dim()];
        m.forward(qs, states, &mut MixerTape::default(), &mut out)
            .unwrap();
        out
    }

    /// By hand, one agent, one hidden unit, a state of 1 whose hypernetworks give `W1 = -2`
    /// (used as 2), `w2 = -3` (used as 3), `b1 = 0.5`, `V = 1`: `q = 1` gives `3 elu(2.5) + 1
    /// = 8.5`, `q = -1` gives `3 elu(-1.5) + 1 = 3 (e^-1.5 - 1) + 1`.
    #[test]
    fn the_mixer_computes_its_formula() {
        let mut m = Mixer::new(1, 1, 1, 1, 0).unwrap();
        // Each hypernetwork's weights 0 and its output bias the value wanted (the V net's
        // hidden unit passes 1 through its ReLU: bias 1, then weight 1 and bias 0).
        for p in m.params_mut() {
            p.fill(0.0);
        }
        let [w1, w2, b1, v] = m.params_mut();
        *w1.last_mut().unwrap() = -2.0;
        *w2.last_mut().unwrap() = -3.0;
        *b1.last_mut().unwrap() = 0.5;
        // v: [1 -> 1 -> 1]: w0, b0, w1, b1.
        v.copy_from_slice(&[0.0, 1.0, 1.0, 0.0]);
        let got = q_tot(&m, &[1.0, -1.0], &[0.3, -0.7]);
        let low = 3.0 * ((-1.5f64).exp() - 1.0) + 1.0;
        assert!((f64::from(got[0]) - 8.5).abs() < 1e-5, "{got:?}");
        assert!((f64::from(got[1]) - low).abs() < 1e-5, "{got:?} vs {low}");
    }

    /// Monotonic in every agent's value, whatever the weights' signs: raising any one `q_i`
    /// never lowers `Q_tot`, and the backward's `dQ_tot / dq_i` are all >= 0.
    #[test]
    fn the_mixer_is_monotonic_in_every_agents_value() {
        for seed in 0..5 {
            let m = Mixer::new(3, 4, 5, 6, seed).unwrap();
            let (qs, states) = rows();
            let base = q_tot(&m, &qs, &states);
            for i in 0..qs.len() {
                let mut up = qs.clone();
                up[i] += 0.5;
                let after = q_tot(&m, &up, &states);
                assert!(after[i / 3] >= base[i / 3], "seed {seed}, value {i}");
            }
            let mut tape = MixerTape::default();
            let mut out = vec![0.0; 2];
            m.forward(&qs, &states, &mut tape, &mut out).unwrap();
            let mut grads = vec![0.0; m.n_params()];
            let mut d_qs = vec![0.0; 6];
            m.backward(&mut tape, &[1.0, 1.0], &mut grads, &mut d_qs)
                .unwrap();
            assert!(d_qs.iter().all(|d| *d >= 0.0), "{d_qs:?}");
        }
    }

    /// The backward against central differences of `f = sum(c * Q_tot)`, for every parameter
    /// and every agent's value. The forwards are f32: each `Q_tot` is a sum of a few dozen
    /// rounded terms, off by up to ~8 eps |Q_tot|, so a difference quotient is off by up to
    /// `8 eps sum |c Q_tot| / h`; h = 1e-3 keeps every ReLU's and |.|'s kink outside the step
    /// here (at 1e-2 one falls inside).
    #[test]
    fn the_mixer_gradient_matches_finite_differences() {
        let m = mixer();
        let (qs, states) = rows();
        let c = [0.8f32, -1.1];
        let objective = |m: &Mixer, qs: &[f32]| {
            let out = q_tot(m, qs, &states);
            out.iter()
                .zip(&c)
                .map(|(q, c)| f64::from(q * c))
                .sum::<f64>()
        };
        let mut tape = MixerTape::default();
        let mut out = vec![0.0; 2];
        m.forward(&qs, &states, &mut tape, &mut out).unwrap();
        let mut grads = vec![0.0; m.n_params()];
        let mut d_qs = vec![0.0; 6];
        m.backward(&mut tape, &c, &mut grads, &mut d_qs).unwrap();
        let h = 1e-3f32;
        let scale: f64 = out
            .iter()
            .zip(&c)
            .map(|(q, c)| f64::from((q * c).abs()))
            .sum();
        let round_off = 8.0 * f64::from(f32::EPSILON) * scale / f64::from(h);
        let close = |fd: f64, g: f64, what: &str| {
            assert!(
                (fd - g).abs() <= round_off + 1e-3 * g.abs(),
                "{what}: analytic {g}, finite differences {fd}"
            );
        };
        for i in 0..qs.len() {
            let (mut up, mut down) = (qs.clone(), qs.clone());
            up[i] += h;
            down[i] -= h;
            let fd = (objective(&m, &up) - objective(&m, &down)) / (2.0 * f64::from(h));
            close(fd, f64::from(d_qs[i]), &format!("value {i}"));
        }
        let mut at = 0;
        for part in 0..4 {
            let len = m.params()[part].len();
            for k in 0..len {
                let shifted = |d: f32| {
                    let mut m = m.clone();
                    m.params_mut()[part][k] += d;
                    objective(&m, &qs)
                };
                let fd = (shifted(h) - shifted(-h)) / (2.0 * f64::from(h));
                close(
                    fd,
                    f64::from(grads[at + k]),
                    &format!("part {part}, parameter {k}"),
                );
            }
            at += len;
        }
    }

    #[test]
    fn greedy_takes_the_best_available_action() {
        let mut out = Vec::new();
        greedy(
            &[3.0, 1.0, 2.0, 0.5, 0.5, -1.0],
            &[0, 1, 1, 0, 0, 0],
            3,
            &mut out,
        );
        assert_eq!(out, [2, 0]);
    }

    #[test]
    fn weights_round_trip_and_another_mixer_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mixer.safetensors");
        let m = mixer();
        m.save(&path).unwrap();
        let mut other = Mixer::new(3, 4, 5, 6, 12).unwrap();
        assert_ne!(other, m);
        other.load(&path).unwrap();
        assert_eq!(other, m);
        assert!(Mixer::new(2, 4, 5, 6, 1).unwrap().load(&path).is_err());
    }
}
