//! The Decision Transformer's joint token sequence as one op, forward and backward.
//!
//! Per step the sequence holds `[RTG, STG, o^1, a^1, ..., o^N, a^N]` (STG when used), then
//! the next step's conditioning tokens; each token is its modality's embedding plus the
//! step's timestep embedding, plus the agent's embedding on agent tokens. Through candle's
//! graph that is a dozen nodes (linear layers, three table lookups, stacks, concatenations,
//! broadcast additions), each allocating an activation-sized tensor forward and one or two
//! backward, for a few thousand tokens of width 32: most of a small model's time outside its
//! blocks. As one op the tokens are written once and each parameter's gradient is summed
//! once. The inputs are data (no gradient); the parameters enter as one flat tensor, so that
//! candle routes each gradient to its variable.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, bail};

use crate::DtInput;
use rayon::prelude::*;

use super::{f32_slice, linear, split_by, split_by_mut};

/// The action embedding: a table of discrete actions or a linear layer of continuous ones.
#[derive(Debug, Clone, Copy)]
pub enum ActionEmbedding<'a> {
    /// `[n_actions, d]`.
    Table(&'a Tensor),
    /// Weight `[d, dim]` and bias `[d]`.
    Linear(&'a Tensor, &'a Tensor),
}

/// The embedding variables, as `DecisionTransformer` holds them.
#[derive(Debug, Clone, Copy)]
pub struct TokenWeights<'a> {
    /// RTG `Linear(1 -> d)`: weight `[d, 1]`, bias `[d]`.
    pub rtg: (&'a Tensor, &'a Tensor),
    /// STG `Linear(S -> d)`, when used: weight `[d, S]`, bias `[d]`.
    pub stg: Option<(&'a Tensor, &'a Tensor)>,
    /// Observation `Linear(O -> d)`: weight `[d, O]`, bias `[d]`.
    pub obs: (&'a Tensor, &'a Tensor),
    /// The action embedding.
    pub action: ActionEmbedding<'a>,
    /// Timestep table `[max_timestep, d]`.
    pub time: &'a Tensor,
    /// Agent table `[N, d]`.
    pub agent: &'a Tensor,
}

/// The sizes of one call.
#[derive(Debug, Clone, Copy)]
struct Sizes {
    b: usize,
    k: usize,
    n: usize,
    o: usize,
    s: usize,
    d: usize,
    /// Conditioning tokens per step: 1 (RTG) or 2 (RTG, STG).
    c: usize,
    /// Actions: table rows (discrete) or input width (continuous).
    a: usize,
    discrete: bool,
    /// Timestep table rows.
    times: usize,
}

impl Sizes {
    fn per_step(self) -> usize {
        self.c + 2 * self.n
    }

    fn tokens(self) -> usize {
        self.k * self.per_step() + self.c
    }

    /// Lengths of the packed parameters: rtg w, b; stg w, b (or none); obs w, b; action
    /// table, or w and b; time; agent.
    fn lengths(self) -> [usize; 10] {
        let Sizes { d, s, o, a, .. } = self;
        let stg = self.c == 2;
        let (action_w, action_b) = if self.discrete {
            (a * d, 0)
        } else {
            (d * a, d)
        };
        [
            d,
            d,
            if stg { d * s } else { 0 },
            if stg { d } else { 0 },
            d * o,
            d,
            action_w,
            action_b,
            self.times * d,
            self.n * d,
        ]
    }

    fn total(self) -> usize {
        self.lengths().iter().sum()
    }
}

/// The packed parameters, split.
struct Params<T> {
    rtg_w: T,
    rtg_b: T,
    stg_w: T,
    stg_b: T,
    obs_w: T,
    obs_b: T,
    action_w: T,
    action_b: T,
    time: T,
    agent: T,
}

impl<T> From<[T; 10]> for Params<T> {
    fn from(a: [T; 10]) -> Self {
        let [
            rtg_w,
            rtg_b,
            stg_w,
            stg_b,
            obs_w,
            obs_b,
            action_w,
            action_b,
            time,
            agent,
        ] = a;
        Params {
            rtg_w,
            rtg_b,
            stg_w,
            stg_b,
            obs_w,
            obs_b,
            action_w,
            action_b,
            time,
            agent,
        }
    }
}

fn split(flat: &[f32], sizes: Sizes) -> Params<&[f32]> {
    split_by(flat, sizes.lengths()).into()
}

fn split_mut(flat: &mut [f32], sizes: Sizes) -> Params<&mut [f32]> {
    split_by_mut(flat, sizes.lengths()).into()
}

/// The op's data, copied out of the input tensors.
struct Data {
    obs: Vec<f32>,
    /// Discrete action indices (empty for continuous actions).
    action_ids: Vec<u32>,
    /// Continuous actions (empty for discrete ones).
    action_values: Vec<f32>,
    rtg: Vec<f32>,
    stg: Vec<f32>,
    /// Clamped to the table, `[B, K + 1]`: each step's and the next step's.
    times: Vec<usize>,
    next_rtg: Vec<f32>,
    next_stg: Vec<f32>,
    agent_ids: Vec<usize>,
}

#[derive(Clone)]
struct JointTokens {
    sizes: Sizes,
    data: Arc<Data>,
}

/// `dst += src`.
fn add(dst: &mut [f32], src: &[f32]) {
    dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
}

impl JointTokens {
    /// Writes the tokens of window `w` into `out [L, d]`, given its observation and action
    /// embeddings (`[K N, d]` each, biases included).
    fn window(&self, w: usize, flat: &[f32], obs_e: &[f32], act_e: &[f32], out: &mut [f32]) {
        let Sizes { k, n, s, d, c, .. } = self.sizes;
        let p = split(flat, self.sizes);
        let data = &self.data;
        let time = |t: usize| {
            let row = data.times[w * (k + 1) + t];
            &p.time[row * d..(row + 1) * d]
        };
        let mut tokens = out.chunks_exact_mut(d);
        let cond = |tokens: &mut std::slice::ChunksExactMut<'_, f32>,
                    rtg: f32,
                    stg: &[f32],
                    time: &[f32]| {
            let tok = tokens.next().expect("the window's tokens");
            for j in 0..d {
                tok[j] = p.rtg_w[j] * rtg + p.rtg_b[j] + time[j];
            }
            if c == 2 {
                let tok = tokens.next().expect("the window's tokens");
                for j in 0..d {
                    let row = &p.stg_w[j * s..(j + 1) * s];
                    tok[j] =
                        row.iter().zip(stg).map(|(w, x)| w * x).sum::<f32>() + p.stg_b[j] + time[j];
                }
            }
        };
        for t in 0..k {
            let at = w * k + t;
            let step_time = time(t);
            cond(
                &mut tokens,
                data.rtg[at],
                data.stg.get(at * s..(at + 1) * s).unwrap_or(&[]),
                step_time,
            );
            for pos in 0..n {
                let agent = data.agent_ids[w * n + pos];
                let agent = &p.agent[agent * d..(agent + 1) * d];
                let e = (t * n + pos) * d;
                for embedding in [&obs_e[e..e + d], &act_e[e..e + d]] {
                    let tok = tokens.next().expect("the window's tokens");
                    for (((x, e), a), te) in tok.iter_mut().zip(embedding).zip(agent).zip(step_time)
                    {
                        *x = e + a + te;
                    }
                }
            }
        }
        cond(
            &mut tokens,
            data.next_rtg[w],
            data.next_stg.get(w * s..(w + 1) * s).unwrap_or(&[]),
            time(k),
        );
    }

    /// Each window's observation and action embeddings, `[B K N, d]` each.
    fn agent_embeddings(&self, flat: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let Sizes { b, k, n, d, .. } = self.sizes;
        let p = split(flat, self.sizes);
        let rows = b * k * n;
        let mut obs_e = vec![0f32; rows * d];
        linear::forward_into(&self.data.obs, p.obs_w, p.obs_b, &mut obs_e);
        let mut act_e = vec![0f32; rows * d];
        if self.sizes.discrete {
            for (row, &a) in act_e.chunks_exact_mut(d).zip(&self.data.action_ids) {
                let a = a as usize;
                row.copy_from_slice(&p.action_w[a * d..(a + 1) * d]);
            }
        } else {
            linear::forward_into(&self.data.action_values, p.action_w, p.action_b, &mut act_e);
        }
        (obs_e, act_e)
    }
}

impl CustomOp1 for JointTokens {
    fn name(&self) -> &'static str {
        "madt-joint-tokens"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let flat = f32_slice(s, l, self.name())?;
        if flat.len() != self.sizes.total() {
            bail!("{}: the parameters do not match the sizes", self.name());
        }
        let Sizes { b, k, n, d, .. } = self.sizes;
        let tokens = self.sizes.tokens();
        let (obs_e, act_e) = self.agent_embeddings(flat);
        let mut out = vec![0f32; b * tokens * d];
        let per_window = k * n * d;
        out.par_chunks_mut(tokens * d)
            .enumerate()
            .for_each(|(w, out)| {
                let at = w * per_window..(w + 1) * per_window;
                self.window(w, flat, &obs_e[at.clone()], &act_e[at], out);
            });
        Ok((CpuStorage::F32(out), Shape::from((b, tokens, d))))
    }

    fn bwd(&self, flat: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        let dy = dy.contiguous()?;
        Ok(Some(flat.apply_op2_no_bwd(
            &dy,
            &JointTokensBackward(self.clone()),
        )?))
    }
}

/// `(flat, dy) -> dflat`.
struct JointTokensBackward(JointTokens);

impl candle_core::CustomOp2 for JointTokensBackward {
    fn name(&self) -> &'static str {
        "madt-joint-tokens-bwd"
    }

    fn cpu_fwd(
        &self,
        sp: &CpuStorage,
        lp: &Layout,
        sdy: &CpuStorage,
        ldy: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let flat = f32_slice(sp, lp, self.name())?;
        let dy = f32_slice(sdy, ldy, self.name())?;
        let op = &self.0;
        let sizes = op.sizes;
        let Sizes {
            b, k, n, s, d, c, ..
        } = sizes;
        let tokens = sizes.tokens();
        if flat.len() != sizes.total() || dy.len() != b * tokens * d {
            bail!("{}: inputs do not match the sizes", self.name());
        }
        let data = &op.data;
        let mut grad = vec![0f32; flat.len()];
        let g = split_mut(&mut grad, sizes);
        // The agent tokens' gradients gathered `[B K N, d]` (for the linear layers' products),
        // and every other parameter summed in token order.
        let rows = b * k * n;
        let (mut d_obs, mut d_act) = (vec![0f32; rows * d], vec![0f32; rows * d]);
        let per_step = sizes.per_step();
        let cond = |tok: &[f32], rtg: f32, stg: &[f32], time: usize, g: &mut Params<&mut [f32]>| {
            let (rtg_tok, stg_tok) = tok.split_at(d);
            g.rtg_w
                .iter_mut()
                .zip(rtg_tok)
                .for_each(|(w, dy)| *w += dy * rtg);
            add(g.rtg_b, rtg_tok);
            add(&mut g.time[time * d..(time + 1) * d], rtg_tok);
            if c == 2 {
                for (row, dy) in g.stg_w.chunks_exact_mut(s).zip(stg_tok) {
                    row.iter_mut().zip(stg).for_each(|(w, x)| *w += dy * x);
                }
                add(g.stg_b, stg_tok);
                add(&mut g.time[time * d..(time + 1) * d], stg_tok);
            }
        };
        let mut g = g;
        for w in 0..b {
            let window = &dy[w * tokens * d..(w + 1) * tokens * d];
            for t in 0..=k {
                let time = data.times[w * (k + 1) + t];
                let start = t * per_step * d;
                if t == k {
                    cond(
                        &window[start..start + c * d],
                        data.next_rtg[w],
                        data.next_stg.get(w * s..(w + 1) * s).unwrap_or(&[]),
                        time,
                        &mut g,
                    );
                    continue;
                }
                let at = w * k + t;
                cond(
                    &window[start..start + c * d],
                    data.rtg[at],
                    data.stg.get(at * s..(at + 1) * s).unwrap_or(&[]),
                    time,
                    &mut g,
                );
                for pos in 0..n {
                    let agent = data.agent_ids[w * n + pos];
                    let o = start + (c + 2 * pos) * d;
                    let (obs_tok, act_tok) = (&window[o..o + d], &window[o + d..o + 2 * d]);
                    let e = ((w * k + t) * n + pos) * d;
                    d_obs[e..e + d].copy_from_slice(obs_tok);
                    d_act[e..e + d].copy_from_slice(act_tok);
                    for tok in [obs_tok, act_tok] {
                        add(&mut g.agent[agent * d..(agent + 1) * d], tok);
                        add(&mut g.time[time * d..(time + 1) * d], tok);
                    }
                }
            }
        }
        linear::weight_grad_into(&d_obs, &data.obs, d, g.obs_w, false);
        linear::column_sums_into(&d_obs, g.obs_b);
        if sizes.discrete {
            for (row, &a) in d_act.chunks_exact(d).zip(&data.action_ids) {
                let a = a as usize;
                add(&mut g.action_w[a * d..(a + 1) * d], row);
            }
        } else {
            linear::weight_grad_into(&d_act, &data.action_values, d, g.action_w, false);
            linear::column_sums_into(&d_act, g.action_b);
        }
        Ok((CpuStorage::F32(grad), Shape::from(flat.len())))
    }
}

/// The joint token sequence `[B, K (c + 2N) + c, d]` of a batch of windows (before the
/// embedding layer norm), with a backward for every variable in `w`: the same values as
/// the composition in `DecisionTransformer::forward` with [`Kernels::Plain`](crate::Kernels).
/// Timesteps past the table share its last row.
///
/// # Shapes
/// See [`DtInput`] and [`TokenWeights`]; `stg` and `next_stg` are ignored without an STG
/// embedding.
pub fn joint_tokens(x: &DtInput<'_>, w: &TokenWeights<'_>) -> Result<Tensor> {
    let (b, k, n, o) = x.obs.dims4()?;
    let (times, d) = w.time.dims2()?;
    let s = x.stg.dim(2)?;
    let c = if w.stg.is_some() { 2 } else { 1 };
    let (a, discrete) = match w.action {
        ActionEmbedding::Table(t) => (t.dim(0)?, true),
        ActionEmbedding::Linear(weight, _) => (weight.dim(1)?, false),
    };
    let sizes = Sizes {
        b,
        k,
        n,
        o,
        s,
        d,
        c,
        a,
        discrete,
        times,
    };
    if times == 0 || k == 0 {
        bail!("joint_tokens: an empty timestep table or window");
    }
    let vec_f32 = |t: &Tensor| -> Result<Vec<f32>> { t.flatten_all()?.to_vec1::<f32>() };
    let vec_u32 = |t: &Tensor| -> Result<Vec<u32>> { t.flatten_all()?.to_vec1::<u32>() };
    let clamp = |t: u32| (t as usize).min(times - 1);
    let steps = vec_u32(x.timesteps)?;
    if steps.len() != b * k {
        bail!(
            "joint_tokens: timesteps {:?} for [{b}, {k}]",
            x.timesteps.dims()
        );
    }
    let times_of: Vec<usize> = steps
        .chunks_exact(k)
        .flat_map(|row| {
            let next = clamp(row[k - 1].saturating_add(1));
            row.iter().map(|&t| clamp(t)).chain(std::iter::once(next))
        })
        .collect();
    let agent_ids: Vec<usize> = vec_u32(x.agent_ids)?
        .into_iter()
        .map(|a| a as usize)
        .collect();
    if agent_ids.len() != b * n || agent_ids.iter().any(|&a| a >= n) {
        bail!("joint_tokens: agent ids must be [{b}, {n}] below {n}");
    }
    let (action_ids, action_values) = if discrete {
        let ids = vec_u32(x.actions)?;
        if ids.len() != b * k * n || ids.iter().any(|&i| i as usize >= a) {
            bail!("joint_tokens: actions must be [{b}, {k}, {n}] below {a}");
        }
        (ids, Vec::new())
    } else {
        let values = vec_f32(x.actions)?;
        if values.len() != b * k * n * a {
            bail!("joint_tokens: actions must be [{b}, {k}, {n}, {a}]");
        }
        (Vec::new(), values)
    };
    let data = Data {
        obs: vec_f32(x.obs)?,
        action_ids,
        action_values,
        rtg: vec_f32(x.rtg)?,
        stg: if c == 2 { vec_f32(x.stg)? } else { Vec::new() },
        times: times_of,
        next_rtg: vec_f32(x.next_rtg)?,
        next_stg: if c == 2 {
            vec_f32(x.next_stg)?
        } else {
            Vec::new()
        },
        agent_ids,
    };
    let expect = |name: &str, len: usize, want: usize| -> Result<()> {
        if len != want {
            bail!("joint_tokens: {name} has {len} values, {want} expected");
        }
        Ok(())
    };
    expect("rtg", data.rtg.len(), b * k)?;
    expect("next_rtg", data.next_rtg.len(), b)?;
    if c == 2 {
        expect("stg", data.stg.len(), b * k * s)?;
        expect("next_stg", data.next_stg.len(), b * s)?;
    }
    // Every variable with the shape its place in the packing expects.
    let mut vars: Vec<(&Tensor, Vec<usize>)> = vec![(w.rtg.0, vec![d, 1]), (w.rtg.1, vec![d])];
    if let Some((sw, sb)) = w.stg {
        vars.extend([(sw, vec![d, s]), (sb, vec![d])]);
    }
    vars.extend([(w.obs.0, vec![d, o]), (w.obs.1, vec![d])]);
    match w.action {
        ActionEmbedding::Table(t) => vars.push((t, vec![a, d])),
        ActionEmbedding::Linear(aw, ab) => vars.extend([(aw, vec![d, a]), (ab, vec![d])]),
    }
    vars.extend([(w.time, vec![times, d]), (w.agent, vec![n, d])]);
    if let Some((v, shape)) = vars.iter().find(|(v, shape)| v.dims() != shape.as_slice()) {
        bail!(
            "joint_tokens: a variable of shape {:?} where {shape:?} was expected",
            v.dims()
        );
    }
    let vars: Vec<&Tensor> = vars.into_iter().map(|(v, _)| v).collect();
    let flat = Tensor::cat(
        &vars
            .iter()
            .map(|v| v.flatten_all())
            .collect::<Result<Vec<_>>>()?,
        0,
    )?;
    debug_assert_eq!(flat.elem_count(), sizes.total());
    flat.apply_op1(JointTokens {
        sizes,
        data: Arc::new(data),
    })
}
