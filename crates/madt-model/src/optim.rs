//! AdamW with decoupled weight decay on chosen parameters only, global gradient-norm clipping,
//! and the warm-up + cosine learning-rate schedule, with a state that can be saved and resumed.
//!
//! `candle_nn::AdamW` decays every variable; transformers are trained with decay on the matmul
//! weights only (not biases, norms or embedding tables, as in GPT-2/DT), so parameters come in
//! two groups here.
//!
//! ```
//! use candle_core::{DType, Device, Tensor, Var};
//! use madt_model::{AdamW, AdamWConfig};
//! let w = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0], &Device::Cpu)?)?;
//! let mut opt = AdamW::new(vec![("w".to_owned(), w.clone(), true)], AdamWConfig::default())?;
//! let loss = w.as_tensor().sqr()?.sum_all()?;
//! let stats = opt.step(&loss.backward()?, 1e-2)?;
//! assert!(stats.grad_norm > 0.0);
//! assert!(w.as_tensor().to_vec1::<f32>()?[0] < 1.0);
//! # Ok::<(), madt_model::ModelError>(())
//! ```

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::{ModelError, Result};

/// AdamW's hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamWConfig {
    /// First-moment decay `beta_1`.
    pub beta1: f64,
    /// Second-moment decay `beta_2`.
    pub beta2: f64,
    /// Denominator term `epsilon`.
    pub eps: f64,
    /// Decoupled weight decay, applied to the parameters marked for it.
    pub weight_decay: f64,
    /// Gradients are scaled so their global L2 norm is at most this (`None`: no clipping).
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.1,
            max_grad_norm: Some(1.0),
        }
    }
}

impl AdamWConfig {
    /// Checks every value is in range.
    pub fn validate(&self) -> Result<()> {
        let ok = (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.eps.is_finite()
            && self.eps > 0.0
            && self.weight_decay.is_finite()
            && self.weight_decay >= 0.0
            && self.max_grad_norm.is_none_or(|m| m.is_finite() && m > 0.0);
        if ok {
            Ok(())
        } else {
            Err(ModelError::InvalidConfig(format!(
                "AdamW needs betas in [0, 1), eps > 0, weight_decay >= 0, max_grad_norm > 0: {self:?}"
            )))
        }
    }
}

impl AdamWConfig {
    /// The factor gradients of global norm `grad_norm` are scaled by; a non-finite norm is an
    /// error (the step must change nothing).
    fn clip_scale(&self, grad_norm: f64) -> Result<f64> {
        if !grad_norm.is_finite() {
            return Err(ModelError::Input {
                name: "grads",
                message: format!("gradient norm is {grad_norm}"),
            });
        }
        Ok(match self.max_grad_norm {
            Some(max) if grad_norm > max => max / grad_norm,
            _ => 1.0,
        })
    }

    /// Adam's bias corrections `(1 - beta_1^t, 1 - beta_2^t)` at step `t` (from 1).
    fn bias_corrections(&self, t: u64) -> (f64, f64) {
        let t = t.min(i32::MAX as u64) as i32;
        (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t))
    }
}

/// One step's constants, in f32: the update both optimisers apply to each parameter.
#[derive(Debug, Clone, Copy)]
struct StepCoefs {
    b1: f32,
    b2: f32,
    eps: f32,
    /// The clip's scale of the gradients.
    scale: f32,
    rate: f32,
    inv_bc1: f32,
    inv_sqrt_bc2: f32,
    /// What a parameter is multiplied by first: `[without decay, with decay]`.
    keep: [f32; 2],
}

impl StepCoefs {
    fn new(c: &AdamWConfig, steps: u64, clip_scale: f64, lr: f64) -> Self {
        let (bc1, bc2) = c.bias_corrections(steps);
        Self {
            b1: c.beta1 as f32,
            b2: c.beta2 as f32,
            eps: c.eps as f32,
            scale: clip_scale as f32,
            rate: lr as f32,
            inv_bc1: (1.0 / bc1) as f32,
            inv_sqrt_bc2: (1.0 / bc2.sqrt()) as f32,
            // Decoupled decay scales the parameter before this step's update.
            keep: [1.0, (1.0 - lr * c.weight_decay) as f32],
        }
    }

    /// The update of one parameter `p` from its gradient `g`, with its moments `m` and `v`.
    #[inline(always)]
    fn apply(&self, p: &mut f32, g: f32, m: &mut f32, v: &mut f32, decay: bool) {
        let g = g * self.scale;
        *m = self.b1 * *m + (1.0 - self.b1) * g;
        *v = self.b2 * *v + (1.0 - self.b2) * g * g;
        *p = *p * self.keep[usize::from(decay)]
            - self.rate * (*m * self.inv_bc1) / (v.sqrt() * self.inv_sqrt_bc2 + self.eps);
    }
}

/// The global L2 norm of gradients given in parts, accumulated in f64.
fn global_norm<'a>(parts: impl Iterator<Item = &'a [f32]>) -> f64 {
    parts
        .flat_map(|g| g.iter())
        .map(|g| f64::from(*g) * f64::from(*g))
        .sum::<f64>()
        .sqrt()
}

struct Param {
    name: String,
    var: Var,
    decay: bool,
    /// The moments, as plain values in the variable's element order.
    m: Vec<f32>,
    v: Vec<f32>,
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// The factor the gradients were scaled by (1 without clipping).
    pub clip_scale: f64,
}

/// AdamW over named variables, each with or without weight decay.
pub struct AdamW {
    params: Vec<Param>,
    config: AdamWConfig,
    steps: u64,
}

impl std::fmt::Debug for AdamW {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AdamW")
            .field("params", &self.params.len())
            .field("config", &self.config)
            .field("steps", &self.steps)
            .finish()
    }
}

impl AdamW {
    /// An optimiser over `(name, variable, decay)` triples (names key the saved state).
    pub fn new(params: Vec<(String, Var, bool)>, config: AdamWConfig) -> Result<Self> {
        config.validate()?;
        let params = params
            .into_iter()
            .map(|(name, var, decay)| {
                let n = var.as_tensor().elem_count();
                Ok(Param {
                    name,
                    m: vec![0.0; n],
                    v: vec![0.0; n],
                    var,
                    decay,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            params,
            config,
            steps: 0,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The hyperparameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.config
    }

    /// One update with learning rate `lr` from `grads` (variables without a gradient are left
    /// alone). A non-finite gradient norm is an error and changes nothing. Each variable is
    /// updated in one pass over its values, the arithmetic of [`FlatAdamW`]: a dozen graph
    /// ops per variable cost more than the update itself on a small model.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<StepStats> {
        let gs = self.gradients(grads)?;
        self.step_values(&gs, lr)
    }

    /// Every parameter's gradient in `grads`, its values flat, in the optimiser's order
    /// (`None`: the parameter has none): what [`step_values`](Self::step_values) takes, for a
    /// caller that combines gradients first (data-parallel training sums them across
    /// processes).
    pub fn gradients(&self, grads: &GradStore) -> Result<Vec<Option<Vec<f32>>>> {
        let gs = (self.params.iter())
            .map(|p| grads.get(p.var.as_tensor()).map(flat_values).transpose())
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(gs)
    }

    /// [`step`](Self::step) from the values [`gradients`](Self::gradients) gave.
    pub fn step_values(&mut self, gs: &[Option<Vec<f32>>], lr: f64) -> Result<StepStats> {
        if gs.len() != self.params.len() {
            return Err(ModelError::Input {
                name: "gradients",
                message: format!("{} for {} parameters", gs.len(), self.params.len()),
            });
        }
        let values = flat_values;
        let grad_norm = global_norm(gs.iter().flatten().map(Vec::as_slice));
        let clip_scale = self.config.clip_scale(grad_norm)?;
        self.steps += 1;
        let coefs = StepCoefs::new(&self.config, self.steps, clip_scale, lr);
        for (p, g) in self.params.iter_mut().zip(gs) {
            let Some(g) = g else {
                continue;
            };
            if g.len() != p.m.len() {
                return Err(ModelError::Input {
                    name: "gradients",
                    message: format!("{} values for {} of {}", g.len(), p.name, p.m.len()),
                });
            }
            let t = p.var.as_tensor();
            let mut w = values(t)?;
            for (((w, &g), m), v) in w.iter_mut().zip(g).zip(&mut p.m).zip(&mut p.v) {
                coefs.apply(w, g, m, v, p.decay);
            }
            let w = Tensor::from_vec(w, t.shape(), t.device())?.to_dtype(t.dtype())?;
            p.var.set(&w)?;
        }
        Ok(StepStats {
            grad_norm,
            clip_scale,
        })
    }

    /// Every parameter's values, flat, in the optimiser's order.
    pub fn parameter_values(&self) -> Result<Vec<Vec<f32>>> {
        let vs = self.params.iter().map(|p| flat_values(p.var.as_tensor()));
        Ok(vs.collect::<candle_core::Result<_>>()?)
    }

    /// Sets every parameter to `values` ([`parameter_values`](Self::parameter_values)'
    /// order and sizes).
    pub fn set_parameter_values(&mut self, values: &[Vec<f32>]) -> Result<()> {
        if values.len() != self.params.len() {
            return Err(ModelError::Input {
                name: "parameters",
                message: format!("{} for {} parameters", values.len(), self.params.len()),
            });
        }
        for (p, v) in self.params.iter().zip(values) {
            let t = p.var.as_tensor();
            let w = Tensor::from_slice(v, t.shape(), t.device())?.to_dtype(t.dtype())?;
            p.var.set(&w)?;
        }
        Ok(())
    }

    /// The moments as tensors `m.<name>` and `v.<name>`, to save beside the weights.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for p in &self.params {
            let t = p.var.as_tensor();
            for (key, values) in [("m", &p.m), ("v", &p.v)] {
                let moment = Tensor::from_slice(values, t.shape(), t.device())
                    .expect("the moments have the variable's element count");
                out.insert(format!("{key}.{}", p.name), moment);
            }
        }
        out
    }

    /// Restores moments saved by [`state`](Self::state) after `steps` steps; every
    /// parameter's moments must be present with its shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, steps: u64) -> Result<()> {
        for p in &mut self.params {
            for (key, slot) in [("m", &mut p.m), ("v", &mut p.v)] {
                let name = format!("{key}.{}", p.name);
                let t = state.get(&name).ok_or_else(|| ModelError::Input {
                    name: "optimizer state",
                    message: format!("`{name}` is missing"),
                })?;
                if t.dims() != p.var.as_tensor().dims() {
                    return Err(ModelError::Input {
                        name: "optimizer state",
                        message: format!(
                            "`{name}` has shape {:?}, the parameter {:?}",
                            t.dims(),
                            p.var.as_tensor().dims()
                        ),
                    });
                }
                *slot = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            }
        }
        self.steps = steps;
        Ok(())
    }
}

/// [`AdamW`] on one flat parameter buffer (a [`FusedMlp`](crate::kernels::FusedMlp)'s), the
/// norm, the clip and the update each one pass over plain slices: the online learners step
/// after every minibatch, where a graph op per parameter tensor costs more than the update.
#[derive(Debug, Clone)]
pub struct FlatAdamW {
    config: AdamWConfig,
    /// Per parameter: whether weight decay applies.
    decays: Vec<bool>,
    m: Vec<f32>,
    v: Vec<f32>,
    steps: u64,
}

impl FlatAdamW {
    /// An optimiser over `n_params` parameters, weight decay on the `decay` ranges only (the
    /// weight matrices; not the biases).
    pub fn new(
        n_params: usize,
        decay: Vec<std::ops::Range<usize>>,
        config: AdamWConfig,
    ) -> Result<Self> {
        config.validate()?;
        if let Some(r) = decay.iter().find(|r| r.start > r.end || r.end > n_params) {
            return Err(ModelError::InvalidConfig(format!(
                "decay range {r:?} is not within the {n_params} parameters"
            )));
        }
        let mut decays = vec![false; n_params];
        for r in decay {
            decays[r].fill(true);
        }
        Ok(Self {
            config,
            decays,
            m: vec![0.0; n_params],
            v: vec![0.0; n_params],
            steps: 0,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The first and second moments, parameter by parameter: with [`steps`](Self::steps),
    /// what a checkpoint keeps to continue the run.
    pub fn moments(&self) -> (&[f32], &[f32]) {
        (&self.m, &self.v)
    }

    /// Continues from saved [`moments`](Self::moments) after `steps` steps; refuses moments
    /// of another size or with a non-finite (or negative second) value.
    pub fn load_moments(&mut self, m: &[f32], v: &[f32], steps: u64) -> Result<()> {
        if m.len() != self.m.len() || v.len() != self.v.len() {
            return Err(ModelError::Input {
                name: "moments",
                message: format!(
                    "{} and {} values for an optimiser of {}",
                    m.len(),
                    v.len(),
                    self.m.len()
                ),
            });
        }
        if !(m.iter().all(|x| x.is_finite()) && v.iter().all(|x| x.is_finite() && *x >= 0.0)) {
            return Err(ModelError::Input {
                name: "moments",
                message: "a moment is not finite, or a second moment is negative".into(),
            });
        }
        self.m.copy_from_slice(m);
        self.v.copy_from_slice(v);
        self.steps = steps;
        Ok(())
    }

    /// One update of `params` with learning rate `lr` from `grads`. A non-finite gradient norm
    /// is an error and changes nothing.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f64) -> Result<StepStats> {
        self.step_parts(&mut [params], &[grads], lr)
    }

    /// [`step`](Self::step) on parameters kept in several buffers (a network's and a
    /// log-std's), taken in order as one: one gradient norm, one clip.
    pub fn step_parts(
        &mut self,
        params: &mut [&mut [f32]],
        grads: &[&[f32]],
        lr: f64,
    ) -> Result<StepStats> {
        let lens: Vec<usize> = params.iter().map(|p| p.len()).collect();
        let grad_lens: Vec<usize> = grads.iter().map(|g| g.len()).collect();
        if lens != grad_lens || lens.iter().sum::<usize>() != self.m.len() {
            return Err(ModelError::Input {
                name: "grads",
                message: format!(
                    "parameter parts {lens:?} and gradient parts {grad_lens:?} for an optimiser \
                     of {}",
                    self.m.len()
                ),
            });
        }
        let grad_norm = global_norm(grads.iter().copied());
        let clip_scale = self.config.clip_scale(grad_norm)?;
        self.steps += 1;
        let coefs = StepCoefs::new(&self.config, self.steps, clip_scale, lr);
        let mut at = 0;
        for (params, grads) in params.iter_mut().zip(grads) {
            let end = at + params.len();
            for ((((p, &g), m), v), &d) in params
                .iter_mut()
                .zip(grads.iter())
                .zip(&mut self.m[at..end])
                .zip(&mut self.v[at..end])
                .zip(&self.decays[at..end])
            {
                coefs.apply(p, g, m, v, d);
            }
            at = end;
        }
        Ok(StepStats {
            grad_norm,
            clip_scale,
        })
    }
}

/// Every variable of `varmap` as `(name, var, decays)` sorted by name (a stable order for the
/// saved moments), `decays(name, dims)` choosing the ones weight decay applies to.
pub fn named_params(
    varmap: &candle_nn::VarMap,
    decays: impl Fn(&str, &[usize]) -> bool,
) -> Vec<(String, Var, bool)> {
    // A poisoned lock still holds valid variables: a panicking reader cannot corrupt them.
    let data = varmap.data().lock().unwrap_or_else(|e| e.into_inner());
    let mut out: Vec<_> = data
        .iter()
        .map(|(name, var)| {
            (
                name.clone(),
                var.clone(),
                decays(name, var.as_tensor().dims()),
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Linear warm-up to the peak rate, then cosine decay to `min_ratio` of it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LrSchedule {
    /// Peak learning rate.
    pub peak: f64,
    /// Steps of linear warm-up from 0.
    pub warmup_steps: u64,
    /// Total steps of the run (the cosine reaches its floor there).
    pub total_steps: u64,
    /// Floor as a fraction of the peak.
    pub min_ratio: f64,
}

impl LrSchedule {
    /// The rate for step `step` (0-based).
    pub fn at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let progress = ((step - self.warmup_steps) as f64 / span as f64).min(1.0);
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
        self.peak * (self.min_ratio + (1.0 - self.min_ratio) * cosine)
    }
}

/// A tensor's values, flat, as f32.
fn flat_values(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedule_warms_up_then_decays_to_the_floor() {
        let s = LrSchedule {
            peak: 1.0,
            warmup_steps: 4,
            total_steps: 104,
            min_ratio: 0.1,
        };
        assert_eq!(s.at(0), 0.25);
        assert_eq!(s.at(3), 1.0);
        assert!((s.at(4) - 1.0).abs() < 1e-12);
        assert!((s.at(54) - 0.55).abs() < 1e-12);
        assert!((s.at(104) - 0.1).abs() < 1e-12);
        assert!((s.at(10_000) - 0.1).abs() < 1e-12);
        assert!((1..104).all(|t| s.at(t) <= s.at(t - 1) || t <= 4));
    }

    #[test]
    fn flat_adamw_continues_from_its_moments_as_if_never_stopped() {
        let config = AdamWConfig::default();
        let grads = |t: usize| -> Vec<f32> { (0..5).map(|i| ((t * 5 + i) as f32).sin()).collect() };
        // Decay on the first three parameters (the weights), not on the last two.
        let new = || FlatAdamW::new(5, std::iter::once(0..3).collect(), config.clone()).unwrap();
        let (mut whole, mut p_whole) = (new(), vec![0.5f32; 5]);
        for t in 0..6 {
            whole.step(&mut p_whole, &grads(t), 1e-2).unwrap();
        }
        let (mut first, mut p) = (new(), vec![0.5f32; 5]);
        for t in 0..3 {
            first.step(&mut p, &grads(t), 1e-2).unwrap();
        }
        let (m, v) = first.moments();
        let mut second = new();
        second.load_moments(m, v, first.steps()).unwrap();
        for t in 3..6 {
            second.step(&mut p, &grads(t), 1e-2).unwrap();
        }
        assert_eq!(p, p_whole);
        assert_eq!(second.steps(), 6);
        assert!(second.load_moments(&[0.0; 4], &[0.0; 5], 1).is_err());
        assert!(second.load_moments(&[0.0; 5], &[-1.0; 5], 1).is_err());
        assert!(second.load_moments(&[f32::NAN; 5], &[0.0; 5], 1).is_err());
    }

    fn var(values: &[f32]) -> Var {
        Var::from_tensor(&Tensor::new(values, &Device::Cpu).unwrap()).unwrap()
    }

    #[test]
    fn first_step_moves_each_weight_by_lr_and_decays_only_marked_ones() {
        // Adam's first bias-corrected step is lr * sign(g) (up to eps).
        let (a, b) = (var(&[1.0, -1.0]), var(&[1.0, -1.0]));
        let config = AdamWConfig {
            weight_decay: 0.5,
            max_grad_norm: None,
            ..AdamWConfig::default()
        };
        let mut opt = AdamW::new(
            vec![
                ("a".into(), a.clone(), true),
                ("b".into(), b.clone(), false),
            ],
            config,
        )
        .unwrap();
        let loss =
            (a.as_tensor().sum_all().unwrap() * 3.0).unwrap() + b.as_tensor().sum_all().unwrap();
        opt.step(&loss.unwrap().backward().unwrap(), 0.1).unwrap();
        let a = a.as_tensor().to_vec1::<f32>().unwrap();
        let b = b.as_tensor().to_vec1::<f32>().unwrap();
        // a: decayed by (1 - 0.1 * 0.5) then stepped; b: stepped only.
        assert!((a[0] - (0.95 - 0.1)).abs() < 1e-6, "{a:?}");
        assert!((a[1] - (-0.95 - 0.1)).abs() < 1e-6, "{a:?}");
        assert!(
            (b[0] - 0.9).abs() < 1e-6 && (b[1] + 1.1).abs() < 1e-6,
            "{b:?}"
        );
    }

    #[test]
    fn clipping_scales_the_global_norm() {
        let w = var(&[0.0, 0.0]);
        let config = AdamWConfig {
            max_grad_norm: Some(1.0),
            ..AdamWConfig::default()
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone(), false)], config).unwrap();
        let g = Tensor::new(&[3.0f32, 4.0], &Device::Cpu).unwrap();
        let loss = (w.as_tensor() * &g).unwrap().sum_all().unwrap();
        let stats = opt.step(&loss.backward().unwrap(), 1e-3).unwrap();
        assert!((stats.grad_norm - 5.0).abs() < 1e-6);
        assert!((stats.clip_scale - 0.2).abs() < 1e-9);
    }

    #[test]
    fn state_round_trips_and_resumed_steps_match() {
        let run = |split: bool| {
            let w = var(&[0.5, -0.25, 2.0]);
            let mk = |w: &Var| {
                AdamW::new(vec![("w".into(), w.clone(), true)], AdamWConfig::default()).unwrap()
            };
            let mut opt = mk(&w);
            for i in 0..6 {
                if split && i == 3 {
                    let (state, steps) = (opt.state(), opt.steps());
                    opt = mk(&w);
                    opt.load_state(&state, steps).unwrap();
                }
                let loss = w.as_tensor().powf(4.0).unwrap().sum_all().unwrap();
                opt.step(&loss.backward().unwrap(), 1e-2).unwrap();
            }
            w.as_tensor().to_vec1::<f32>().unwrap()
        };
        assert_eq!(run(false), run(true));
        let w = var(&[1.0]);
        let mut opt = AdamW::new(vec![("w".into(), w, true)], AdamWConfig::default()).unwrap();
        assert!(opt.load_state(&HashMap::new(), 1).is_err());
    }

    #[test]
    fn rejects_bad_config_and_non_finite_gradients() {
        let bad = AdamWConfig {
            beta1: 1.0,
            ..AdamWConfig::default()
        };
        assert!(AdamW::new(Vec::new(), bad).is_err());
        let w = var(&[1.0]);
        let mut opt =
            AdamW::new(vec![("w".into(), w.clone(), true)], AdamWConfig::default()).unwrap();
        let loss = (w.as_tensor() * f64::NAN).unwrap().sum_all().unwrap();
        assert!(opt.step(&loss.backward().unwrap(), 1e-2).is_err());
        assert_eq!(w.as_tensor().to_vec1::<f32>().unwrap(), [1.0]);
        assert_eq!(opt.steps(), 0);
    }
}
