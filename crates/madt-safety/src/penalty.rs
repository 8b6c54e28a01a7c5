//! The safety penalty of the offline loss (eq. 4 of the paper, read as a constraint).
//!
//! The paper writes `lambda * sum_i max(0, V - v_i)`, which would reward *using* budget. As a
//! constraint it must punish exceeding it:
//!
//! `P = lambda . (1 / |M|) sum_{(b,t) in M} sum_s max(0, v_hat_{b,t,s} - V_s)`,
//! `v_hat_t = v_{t-1} + E_{a ~ pi_theta}[C(tau_t, a)]`,
//!
//! where `v_{t-1}` is the cost already accumulated before step `t` (data, no gradient), the
//! expectation comes from the model's cost head (so the penalty has a gradient with respect to
//! the policy), `M` is the set of real (unpadded) steps and `1/|M|` plays the role of the paper's
//! `1/C_L`. `lambda` is per kind, fixed or from a [`LagrangeMultiplier`](crate::LagrangeMultiplier).
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use madt_safety::{SafetyPenalty, SafetySpec};
//! let dev = Device::Cpu;
//! let spec = SafetySpec::new([("unit_lost", 2.0)])?;
//! let penalty = SafetyPenalty::new(&spec, &dev)?;
//! // One window of 3 steps; the last is padding.
//! let prior = Tensor::new(&[[[0.0f32], [1.5], [9.0]]], &dev)?; // [B=1, T=3, S=1]
//! let expected = Tensor::new(&[[[0.5f32], [1.0], [9.0]]], &dev)?;
//! let mask = Tensor::new(&[[1.0f32, 1.0, 0.0]], &dev)?;
//! let loss = penalty.forward(&prior, &expected, &mask, &[0.1])?;
//! // Step 0 is inside the budget (0.5 <= 2), step 1 is 0.5 over it, step 2 is padding.
//! assert!((loss.to_scalar::<f32>()? - 0.1 * 0.5 / 2.0).abs() < 1e-7);
//! # Ok::<(), madt_safety::SafetyError>(())
//! ```

use candle_core::{DType, Device, Tensor};

use crate::{Result, SafetyError, SafetySpec};

/// The penalty term, with the limits kept on the training device.
#[derive(Debug, Clone)]
pub struct SafetyPenalty {
    limits: Tensor,
    kinds: usize,
}

impl SafetyPenalty {
    /// A penalty for `spec`'s limits, in `f32` on `device`.
    pub fn new(spec: &SafetySpec, device: &Device) -> Result<Self> {
        Self::with_dtype(spec, DType::F32, device)
    }

    /// A penalty whose limits have `dtype` (the inputs must have it too).
    pub fn with_dtype(spec: &SafetySpec, dtype: DType, device: &Device) -> Result<Self> {
        let limits = Tensor::new(spec.limits(), device)?.to_dtype(dtype)?;
        Ok(Self {
            limits,
            kinds: spec.len(),
        })
    }

    /// The penalty, a scalar tensor.
    ///
    /// # Shapes
    /// - `prior_cost`: `[batch, steps, S]`, `v_{t-1}` (equivalently `V - STG_t`)
    /// - `expected_cost`: `[batch, steps, S]`, `E_a[C(tau_t, a)]` from the cost head
    /// - `mask`: `[batch, steps]`, 1 for real steps, 0 for padding
    /// - `lambda`: `S` multipliers, finite and `>= 0`
    /// - output: `[]`
    pub fn forward(
        &self,
        prior_cost: &Tensor,
        expected_cost: &Tensor,
        mask: &Tensor,
        lambda: &[f32],
    ) -> Result<Tensor> {
        self.forward_over(prior_cost, expected_cost, mask, lambda, None)
    }

    /// [`forward`](Self::forward) over `real_steps` real steps (`None`: `mask`'s), for a
    /// batch whose share this is: data-parallel training divides each process's sum by the
    /// whole batch's count, so that the processes' penalties add up to the whole one.
    pub fn forward_over(
        &self,
        prior_cost: &Tensor,
        expected_cost: &Tensor,
        mask: &Tensor,
        lambda: &[f32],
        real_steps: Option<f64>,
    ) -> Result<Tensor> {
        let (b, t, s) = prior_cost
            .dims3()
            .map_err(|_| shape_err("prior_cost", prior_cost, "[batch, steps, S]"))?;
        if s != self.kinds {
            return Err(shape_err(
                "prior_cost",
                prior_cost,
                &format!("[batch, steps, {}]", self.kinds),
            ));
        }
        if expected_cost.dims() != [b, t, s] {
            return Err(shape_err(
                "expected_cost",
                expected_cost,
                &format!("[{b}, {t}, {s}] like prior_cost"),
            ));
        }
        if mask.dims() != [b, t] {
            return Err(shape_err("mask", mask, &format!("[{b}, {t}]")));
        }
        if lambda.len() != s {
            return Err(SafetyError::WrongLength {
                expected: s,
                kinds: s,
                got: lambda.len(),
            });
        }
        if let Some(bad) = lambda.iter().find(|l| !(l.is_finite() && **l >= 0.0)) {
            return Err(SafetyError::InvalidMultiplier(format!(
                "penalty weights must be finite and >= 0, got {bad}"
            )));
        }
        let dtype = expected_cost.dtype();
        let lambda = Tensor::new(lambda, expected_cost.device())?.to_dtype(dtype)?;
        let overshoot = (prior_cost + expected_cost)?
            .broadcast_sub(&self.limits)?
            .relu()?
            .broadcast_mul(&lambda)?
            .sum(2)?;
        let real_steps = match real_steps {
            Some(n) => n,
            None => mask.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?,
        };
        let total = (overshoot * mask)?.sum_all()?;
        Ok((total / real_steps.max(1.0))?)
    }
}

fn shape_err(name: &'static str, t: &Tensor, expected: &str) -> SafetyError {
    SafetyError::Shape {
        name,
        got: t.dims().to_vec(),
        expected: expected.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn setup(limits: &[f32]) -> (SafetySpec, SafetyPenalty) {
        let spec = SafetySpec::new(
            limits
                .iter()
                .enumerate()
                .map(|(i, v)| (format!("k{i}"), *v)),
        )
        .unwrap();
        let penalty = SafetyPenalty::with_dtype(&spec, DType::F64, &Device::Cpu).unwrap();
        (spec, penalty)
    }

    /// Deterministic values spread on both sides of the limit, away from the kink at 0.
    fn values(n: usize, seed: u64, scale: f64) -> Vec<f64> {
        let mut x = seed;
        (0..n)
            .map(|_| {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = (x >> 11) as f64 / (1u64 << 53) as f64;
                let v = scale * u;
                if (v - 1.0).abs() < 0.05 { v + 0.2 } else { v }
            })
            .collect()
    }

    #[test]
    fn gradient_matches_finite_differences() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let (_, penalty) = setup(&[1.0, 2.0]);
        let (b, t, s) = (2, 3, 2);
        // prior + expected - V lands on both sides of 0 for different entries.
        let prior = Tensor::from_vec(values(b * t * s, 1, 1.5), (b, t, s), &dev)?;
        let exp0 = values(b * t * s, 2, 1.0);
        let mask = Tensor::from_vec(vec![1.0f64, 1.0, 0.0, 1.0, 1.0, 1.0], (b, t), &dev)?;
        let lambda = [0.7f32, 1.3];
        let limits = [1.0, 2.0];
        let var = Var::from_tensor(&Tensor::from_vec(exp0.clone(), (b, t, s), &dev)?)?;
        let loss = penalty.forward(&prior, var.as_tensor(), &mask, &lambda)?;
        let grads = loss.backward()?;
        let grad = grads
            .get(var.as_tensor())
            .expect("expected_cost has a gradient");
        let grad = grad.flatten_all()?.to_vec1::<f64>()?;
        let prior_v = prior.flatten_all()?.to_vec1::<f64>()?;
        let mask_v = mask.flatten_all()?.to_vec1::<f64>()?;
        let eval = |e: &[f64]| {
            let mut sum = 0.0;
            for i in 0..b * t * s {
                let k = i % s;
                sum += mask_v[i / s] * lambda[k] as f64 * (prior_v[i] + e[i] - limits[k]).max(0.0);
            }
            sum / 5.0
        };
        assert!((loss.to_scalar::<f64>()? - eval(&exp0)).abs() < 1e-12);
        let h = 1e-6;
        let mut any_nonzero = false;
        for i in 0..exp0.len() {
            let (mut up, mut down) = (exp0.clone(), exp0.clone());
            up[i] += h;
            down[i] -= h;
            let fd = (eval(&up) - eval(&down)) / (2.0 * h);
            assert!(
                (fd - grad[i]).abs() < 1e-6,
                "entry {i}: fd {fd} vs backward {}",
                grad[i]
            );
            any_nonzero |= grad[i] != 0.0;
        }
        assert!(
            any_nonzero,
            "the test must exercise the active side of the hinge"
        );
        Ok(())
    }

    #[test]
    fn zero_with_zero_gradient_inside_the_budget() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let (_, penalty) = setup(&[3.0]);
        let prior = Tensor::new(&[[[0.0f64], [1.0], [2.0]]], &dev)?;
        let var = Var::from_tensor(&Tensor::new(&[[[0.5f64], [0.5], [0.9]]], &dev)?)?;
        let mask = Tensor::new(&[[1.0f64, 1.0, 1.0]], &dev)?;
        let loss = penalty.forward(&prior, var.as_tensor(), &mask, &[10.0])?;
        assert_eq!(loss.to_scalar::<f64>()?, 0.0);
        let grads = loss.backward()?;
        let g = grads.get(var.as_tensor()).expect("gradient tensor");
        assert!(g.flatten_all()?.to_vec1::<f64>()?.iter().all(|x| *x == 0.0));
        Ok(())
    }

    #[test]
    fn padding_contributes_nothing() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let (_, penalty) = setup(&[1.0]);
        let prior = Tensor::new(&[[[5.0f64], [5.0]]], &dev)?;
        let expected = Tensor::new(&[[[1.0f64], [1.0]]], &dev)?;
        let none = Tensor::new(&[[0.0f64, 0.0]], &dev)?;
        assert_eq!(
            penalty
                .forward(&prior, &expected, &none, &[1.0])?
                .to_scalar::<f64>()?,
            0.0
        );
        let one = Tensor::new(&[[1.0f64, 0.0]], &dev)?;
        assert_eq!(
            penalty
                .forward(&prior, &expected, &one, &[1.0])?
                .to_scalar::<f64>()?,
            5.0
        );
        Ok(())
    }

    #[test]
    fn rejects_bad_shapes_and_weights() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let (_, penalty) = setup(&[1.0, 1.0]);
        let x = Tensor::zeros((1, 2, 2), DType::F64, &dev)?;
        let mask = Tensor::ones((1, 2), DType::F64, &dev)?;
        let wrong_s = Tensor::zeros((1, 2, 3), DType::F64, &dev)?;
        assert!(matches!(
            penalty.forward(&wrong_s, &wrong_s, &mask, &[1.0, 1.0]),
            Err(SafetyError::Shape {
                name: "prior_cost",
                ..
            })
        ));
        let flat = Tensor::zeros((2, 2), DType::F64, &dev)?;
        assert!(matches!(
            penalty.forward(&flat, &x, &mask, &[1.0, 1.0]),
            Err(SafetyError::Shape {
                name: "prior_cost",
                ..
            })
        ));
        assert!(matches!(
            penalty.forward(&x, &wrong_s, &mask, &[1.0, 1.0]),
            Err(SafetyError::Shape {
                name: "expected_cost",
                ..
            })
        ));
        assert!(matches!(
            penalty.forward(&x, &x, &x, &[1.0, 1.0]),
            Err(SafetyError::Shape { name: "mask", .. })
        ));
        assert!(matches!(
            penalty.forward(&x, &x, &mask, &[1.0]),
            Err(SafetyError::WrongLength { .. })
        ));
        assert!(matches!(
            penalty.forward(&x, &x, &mask, &[1.0, -1.0]),
            Err(SafetyError::InvalidMultiplier(_))
        ));
        Ok(())
    }
}
