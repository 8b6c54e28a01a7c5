//! The Decision Transformer: gradients reach every parameter, the causal structure of the
//! token layout holds, masks are exact, checkpoints round-trip and refuse what does not fit.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::{VarBuilder, VarMap};
use madt_model::{
    ActionKind, AgentMode, DecisionTransformer, DtConfig, DtInput, DtTask, Kernels, ModelError,
    decision_transformer, load_checkpoint, masked_logits, save_checkpoint,
};

const B: usize = 2;
const K: usize = 3;
const N: usize = 3;
const O: usize = 5;
const A: usize = 4;
const S: usize = 2;

fn config(mode: AgentMode, use_stg: bool) -> DtConfig {
    DtConfig {
        d_model: 16,
        n_layers: 2,
        n_heads: 2,
        context_len: K,
        max_timestep: 50,
        agent_mode: mode,
        use_stg,
        ..DtConfig::so2_base()
    }
}

fn task(action: ActionKind) -> DtTask {
    DtTask {
        n_agents: N,
        obs_dim: O,
        action,
        n_safety: S,
    }
}

struct Inputs {
    obs: Tensor,
    actions: Tensor,
    rtg: Tensor,
    stg: Tensor,
    timesteps: Tensor,
    next_rtg: Tensor,
    next_stg: Tensor,
    agent_ids: Tensor,
}

impl Inputs {
    fn new(continuous: bool) -> Self {
        let dev = Device::Cpu;
        let actions = if continuous {
            Tensor::randn(0f32, 1.0, (B, K, N, 2), &dev).unwrap()
        } else {
            Tensor::from_vec(
                (0..B * K * N).map(|i| (i % A) as u32).collect::<Vec<_>>(),
                (B, K, N),
                &dev,
            )
            .unwrap()
        };
        Self {
            obs: Tensor::randn(0f32, 1.0, (B, K, N, O), &dev).unwrap(),
            actions,
            rtg: Tensor::randn(0f32, 1.0, (B, K), &dev).unwrap(),
            stg: Tensor::rand(0f32, 1.0, (B, K, S), &dev).unwrap(),
            timesteps: Tensor::from_vec(
                (0..B * K).map(|i| (i % K) as u32 + 4).collect::<Vec<_>>(),
                (B, K),
                &dev,
            )
            .unwrap(),
            next_rtg: Tensor::randn(0f32, 1.0, B, &dev).unwrap(),
            next_stg: Tensor::rand(0f32, 1.0, (B, S), &dev).unwrap(),
            agent_ids: Tensor::from_vec(vec![2u32, 0, 1, 0, 1, 2], (B, N), &dev).unwrap(),
        }
    }

    fn view(&self) -> DtInput<'_> {
        DtInput {
            obs: &self.obs,
            actions: &self.actions,
            rtg: &self.rtg,
            stg: &self.stg,
            timesteps: &self.timesteps,
            next_rtg: &self.next_rtg,
            next_stg: &self.next_stg,
            agent_ids: &self.agent_ids,
        }
    }
}

fn build(cfg: &DtConfig, t: &DtTask) -> (DecisionTransformer, VarMap) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = decision_transformer(cfg, t, vb).unwrap();
    // Seeded, and with weights large enough that every dependency the structure test looks
    // for moves the outputs well above its threshold (N(0, 0.02) weights can leave an
    // existing dependency below 1e-6).
    madt_model::reinitialise_with(&varmap, 7, |_, _| 0.2).unwrap();
    (model, varmap)
}

#[test]
fn every_parameter_receives_a_finite_nonzero_gradient() {
    let cases = [
        (AgentMode::Joint, true, ActionKind::Discrete { n: A }),
        (AgentMode::Joint, false, ActionKind::Discrete { n: A }),
        (AgentMode::Independent, true, ActionKind::Discrete { n: A }),
        (AgentMode::Joint, true, ActionKind::Continuous { dim: 2 }),
    ];
    for (mode, stg, action) in cases {
        let continuous = matches!(action, ActionKind::Continuous { .. });
        let (model, varmap) = build(&config(mode, stg), &task(action));
        let x = Inputs::new(continuous);
        let out = model.forward(&x.view(), Kernels::Fused, false).unwrap();
        let target = |t: &Tensor| Tensor::randn(0f32, 1.0, t.shape(), &Device::Cpu).unwrap();
        let mse = |t: &Tensor| (t - target(t)).unwrap().sqr().unwrap().mean_all().unwrap();
        let policy = if continuous {
            let std = out.log_std.as_ref().unwrap();
            ((&out.action - &x.actions).unwrap().sqr().unwrap() + std)
                .unwrap()
                .mean_all()
                .unwrap()
        } else {
            let logits = out.action.reshape((B * K * N, A)).unwrap();
            candle_nn::loss::cross_entropy(&logits, &x.actions.flatten_all().unwrap()).unwrap()
        };
        let mut loss = (policy + mse(&out.q) + mse(&out.value) + mse(&out.cost)).unwrap();
        if let Some(c) = &out.action_cost {
            assert_eq!(c.dims(), &[B, K, N, A, S]);
            loss = (loss + mse(c)).unwrap();
        }
        assert_eq!(out.action_cost.is_some(), !continuous);
        let grads = loss.backward().unwrap();
        let data = varmap.data().lock().unwrap();
        for (name, var) in data.iter() {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{mode:?}/{stg}: `{name}` got no gradient"));
            let g = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(
                g.iter().all(|v| v.is_finite()),
                "`{name}`: non-finite gradient"
            );
            assert!(
                g.iter().any(|v| *v != 0.0),
                "{mode:?}/{stg}: `{name}` has an all-zero gradient"
            );
        }
        assert_eq!(out.value.dims(), &[B, K + 1]);
        assert_eq!(out.cost.dims(), &[B, K, N, S]);
        assert_eq!(out.q.dims(), &[B, K, N]);
    }
}

fn logits_of(model: &DecisionTransformer, x: &Inputs) -> (Tensor, Tensor) {
    let out = model.forward(&x.view(), Kernels::Fused, false).unwrap();
    (out.action, out.value)
}

fn changed(a: &Tensor, b: &Tensor) -> bool {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
        > 1e-6
}

#[test]
fn the_causal_structure_of_the_token_layout() {
    let (model, _) = build(
        &config(AgentMode::Joint, true),
        &task(ActionKind::Discrete { n: A }),
    );
    let x = Inputs::new(false);
    let (logits, value) = logits_of(&model, &x);
    // Change the action of the agent acting second at step 1 of batch row 0.
    let mut actions = x.actions.to_vec3::<u32>().unwrap();
    actions[0][1][1] = (actions[0][1][1] + 1) % A as u32;
    let y = Inputs {
        actions: Tensor::new(actions, &Device::Cpu).unwrap(),
        obs: x.obs.clone(),
        rtg: x.rtg.clone(),
        stg: x.stg.clone(),
        timesteps: x.timesteps.clone(),
        next_rtg: x.next_rtg.clone(),
        next_stg: x.next_stg.clone(),
        agent_ids: x.agent_ids.clone(),
    };
    let (logits2, value2) = logits_of(&model, &y);
    let at = |l: &Tensor, t: usize, agent: usize| l.i((0, t, agent)).unwrap();
    assert!(
        !changed(&at(&logits, 1, 0), &at(&logits2, 1, 0)),
        "the first agent cannot see later actions of its step"
    );
    assert!(
        !changed(&at(&logits, 1, 1), &at(&logits2, 1, 1)),
        "an agent's action is predicted without it"
    );
    assert!(
        changed(&at(&logits, 1, 2), &at(&logits2, 1, 2)),
        "the third agent sees the second's action"
    );
    assert!(
        changed(&at(&logits, 2, 0), &at(&logits2, 2, 0)),
        "later steps see it"
    );
    assert!(
        !changed(&value.i((0, 1)).unwrap(), &value2.i((0, 1)).unwrap()),
        "the value of a step precedes its actions"
    );
    assert!(
        changed(&value.i((0, 2)).unwrap(), &value2.i((0, 2)).unwrap()),
        "the next step's value query sees them"
    );
    assert!(
        !changed(&logits.i(1).unwrap(), &logits2.i(1).unwrap()),
        "other batch rows are untouched"
    );

    // Independent agents see nobody else.
    let (model, _) = build(
        &config(AgentMode::Independent, true),
        &task(ActionKind::Discrete { n: A }),
    );
    let (l1, _) = logits_of(&model, &x);
    let (l2, _) = logits_of(&model, &y);
    assert!(!changed(&at(&l1, 1, 2), &at(&l2, 1, 2)) && !changed(&at(&l1, 2, 0), &at(&l2, 2, 0)));
    assert!(
        changed(&at(&l1, 2, 1), &at(&l2, 2, 1)),
        "an agent sees its own past actions"
    );
}

#[test]
fn masked_actions_get_probability_exactly_zero() {
    let dev = Device::Cpu;
    let logits = Tensor::randn(0f32, 1.0, (3, 4), &dev).unwrap();
    let avail = Tensor::new(&[[1u8, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]], &dev).unwrap();
    let p = madt_model::kernels::softmax_last_dim(&masked_logits(&logits, &avail).unwrap())
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    assert_eq!((p[0][1], p[0][3], p[1][0]), (0.0, 0.0, 0.0));
    assert_eq!(p[1][3], 1.0);
    assert!(
        p[2].iter().all(|x| x.is_finite() && *x > 0.0),
        "padding rows stay finite"
    );
}

#[test]
fn checkpoints_round_trip_and_refuse_what_does_not_fit() {
    let dir = std::env::temp_dir().join(format!("madt-model-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let t = task(ActionKind::Discrete { n: A });
    let (model, varmap) = build(&config(AgentMode::Joint, true), &t);
    save_checkpoint(&dir, &model, &varmap).unwrap();
    let (loaded, _) = load_checkpoint(&dir, Some(&t), &Device::Cpu).unwrap();
    let x = Inputs::new(false);
    assert!(!changed(
        &logits_of(&model, &x).0,
        &logits_of(&loaded, &x).0
    ));

    let other = DtTask { n_agents: 5, ..t };
    assert!(matches!(
        load_checkpoint(&dir, Some(&other), &Device::Cpu),
        Err(ModelError::Checkpoint { .. })
    ));

    let weights = dir.join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    let original = tensors.clone();
    tensors.remove("head.q.bias");
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    let e = load_checkpoint(&dir, None, &Device::Cpu)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("`head.q.bias` is missing"), "{e}");

    let mut tensors = original.clone();
    tensors.insert(
        "head.extra".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    let e = load_checkpoint(&dir, None, &Device::Cpu)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("`head.extra` is not part of this model"), "{e}");

    let mut tensors = original.clone();
    tensors.insert(
        "embed.obs.weight".into(),
        Tensor::zeros((16, 6), DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    let e = load_checkpoint(&dir, None, &Device::Cpu)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("`embed.obs.weight`"), "{e}");

    std::fs::write(dir.join("config.json"), "{\"config\": {}}").unwrap();
    assert!(matches!(
        load_checkpoint(&dir, None, &Device::Cpu),
        Err(ModelError::Checkpoint { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_inputs_are_typed_errors() {
    let (model, _) = build(
        &config(AgentMode::Joint, true),
        &task(ActionKind::Discrete { n: A }),
    );
    let x = Inputs::new(false);
    let bad = Tensor::zeros((B, K + 1), DType::F32, &Device::Cpu).unwrap();
    let v = DtInput {
        rtg: &bad,
        ..x.view()
    };
    assert!(matches!(
        model.forward(&v, Kernels::Fused, false),
        Err(ModelError::Input { name: "rtg", .. })
    ));
    let obs = Tensor::zeros((B, K, N, O + 1), DType::F32, &Device::Cpu).unwrap();
    let v = DtInput {
        obs: &obs,
        ..x.view()
    };
    assert!(matches!(
        model.forward(&v, Kernels::Fused, false),
        Err(ModelError::Input { name: "obs", .. })
    ));
}

#[test]
fn timesteps_past_the_table_share_its_last_row() {
    // An episode longer than `max_timestep` must not fail the batched forward: its late steps
    // embed as the last row, as the incremental decoder does.
    let (model, _) = build(
        &config(AgentMode::Joint, true),
        &task(ActionKind::Discrete { n: A }),
    );
    let mut x = Inputs::new(false);
    let at = |t: u32| Tensor::from_vec(vec![t; B * K], (B, K), &Device::Cpu).unwrap();
    x.timesteps = at(49);
    let last = model
        .forward(&x.view(), Kernels::Fused, false)
        .unwrap()
        .action;
    x.timesteps = at(500);
    let past = model
        .forward(&x.view(), Kernels::Fused, false)
        .unwrap()
        .action;
    let diff = (last - past).unwrap().abs().unwrap().max_all().unwrap();
    assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
}

/// `max |a - b|` over `max |b|` (at least 1e-3, so that tiny outputs are not judged by
/// their rounding alone).
fn relative_gap(a: &Tensor, b: &Tensor) -> f32 {
    let scale = b
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let gap = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    gap.to_scalar::<f32>().unwrap() / scale.max(1e-3)
}

/// The models the last-step forwards are checked on: joint with and without STG, independent,
/// continuous actions in both modes.
const LAST_STEP_CASES: [(AgentMode, bool, ActionKind); 5] = [
    (AgentMode::Joint, true, ActionKind::Discrete { n: A }),
    (AgentMode::Joint, false, ActionKind::Discrete { n: A }),
    (AgentMode::Independent, true, ActionKind::Discrete { n: A }),
    (AgentMode::Joint, true, ActionKind::Continuous { dim: 2 }),
    (
        AgentMode::Independent,
        true,
        ActionKind::Continuous { dim: 2 },
    ),
];

/// Every variable of `varmap` has a gradient in both or in neither, the same to 1e-4.
fn assert_same_gradients(what: &str, varmap: &VarMap, a: &GradStore, b: &GradStore) {
    let data = varmap.data().lock().unwrap();
    for (name, var) in data.iter() {
        match (a.get(var.as_tensor()), b.get(var.as_tensor())) {
            (Some(a), Some(b)) => {
                let gap = relative_gap(b, a);
                assert!(gap < 1e-4, "{what}: `{name}`'s gradient differs by {gap}");
            }
            (None, None) => {}
            (a, b) => panic!(
                "{what}: `{name}` has a gradient in one forward only ({} / {})",
                a.is_some(),
                b.is_some()
            ),
        }
    }
}

#[test]
fn the_last_step_forward_is_the_last_step_of_the_forward() {
    for kernels in [Kernels::Fused, Kernels::Plain] {
        for (mode, stg, action) in LAST_STEP_CASES {
            let what = format!("{kernels:?} {mode:?} stg {stg} {action:?}");
            let continuous = matches!(action, ActionKind::Continuous { .. });
            let (model, varmap) = build(&config(mode, stg), &task(action));
            let x = Inputs::new(continuous);
            let full = model.forward(&x.view(), kernels, true).unwrap();
            let last = model.forward_last_step(&x.view(), kernels, true).unwrap();
            let step = |t: &Tensor| t.narrow(1, K - 1, 1).unwrap();
            let pairs = [
                ("action", step(&full.action), last.action.clone()),
                ("q", step(&full.q), last.q.clone()),
                (
                    "value",
                    full.value.narrow(1, K - 1, 2).unwrap(),
                    last.value.clone(),
                ),
                ("cost", step(&full.cost), last.cost.clone()),
            ];
            for (name, f, l) in &pairs {
                assert_eq!(f.dims(), l.dims(), "{what}: {name}");
                let gap = relative_gap(l, f);
                assert!(gap < 1e-5, "{what}: {name} differs by {gap}");
            }
            if let (Some(f), Some(l)) = (&full.action_cost, &last.action_cost) {
                assert!(relative_gap(l, &step(f)) < 1e-5, "{what}: action_cost");
            }
            if let (Some(f), Some(l)) = (&full.log_std, &last.log_std) {
                assert!(relative_gap(l, &step(f)) < 1e-5, "{what}: log_std");
            }
            // The attention of the last queries: the full one's last rows.
            let (fa, la) = (full.attention.unwrap(), last.attention.unwrap());
            let (tokens, queries) = (fa.dim(2).unwrap(), la.dim(2).unwrap());
            assert_eq!(la.dim(3).unwrap(), tokens, "{what}: every key");
            let rows = fa.narrow(2, tokens - queries, queries).unwrap();
            assert!(relative_gap(&la, &rows) < 1e-5, "{what}: attention");
            // And the same gradients for a loss on the last step.
            let r = Tensor::randn(0f32, 1.0, last.action.shape(), &Device::Cpu).unwrap();
            let rv = Tensor::randn(0f32, 1.0, last.value.shape(), &Device::Cpu).unwrap();
            let loss = |action: &Tensor, value: &Tensor| {
                let a = (action * &r).unwrap().sum_all().unwrap();
                let v = (value * &rv).unwrap().sum_all().unwrap();
                (a + v).unwrap().backward().unwrap()
            };
            let gf = loss(
                &step(&full.action),
                &full.value.narrow(1, K - 1, 2).unwrap(),
            );
            let gl = loss(&last.action, &last.value);
            assert_same_gradients(&what, &varmap, &gf, &gl);
        }
    }
}

#[test]
fn the_last_policy_forward_is_the_policy_of_the_forward_at_the_last_step() {
    for kernels in [Kernels::Fused, Kernels::Plain] {
        for (mode, stg, action) in LAST_STEP_CASES {
            let what = format!("{kernels:?} {mode:?} stg {stg} {action:?}");
            let continuous = matches!(action, ActionKind::Continuous { .. });
            let (model, varmap) = build(&config(mode, stg), &task(action));
            let x = Inputs::new(continuous);
            let full = model.forward(&x.view(), kernels, true).unwrap();
            let policy = model.forward_last_policy(&x.view(), kernels, true).unwrap();
            let step = |t: &Tensor| t.narrow(1, K - 1, 1).unwrap();
            assert_eq!(policy.action.dims(), step(&full.action).dims(), "{what}");
            let gap = relative_gap(&policy.action, &step(&full.action));
            assert!(gap < 1e-5, "{what}: action differs by {gap}");
            match (&full.log_std, &policy.log_std) {
                (Some(f), Some(p)) => assert!(relative_gap(p, &step(f)) < 1e-5, "{what}"),
                (None, None) => {}
                _ => panic!("{what}: a log-std in one forward only"),
            }
            // The attention rows of the last step's observation tokens and of the value
            // query after the window, in that order.
            let (fa, pa) = (full.attention.unwrap(), policy.attention.unwrap());
            let tokens = fa.dim(2).unwrap();
            let c = 1 + usize::from(stg);
            let (per_step, agents) = match mode {
                AgentMode::Joint => (c + 2 * N, N),
                AgentMode::Independent => (c + 2, 1),
            };
            let first_obs = (K - 1) * per_step + c;
            let rows: Vec<u32> = (0..agents)
                .map(|a| (first_obs + 2 * a) as u32)
                .chain([tokens as u32 - 1])
                .collect();
            let rows = Tensor::new(rows, &Device::Cpu).unwrap();
            let expected = fa.index_select(&rows, 2).unwrap();
            assert_eq!(pa.dims(), expected.dims(), "{what}: attention");
            assert!(relative_gap(&pa, &expected) < 1e-5, "{what}: attention");
            // And the same gradients for a loss on the last step's actions.
            let r = Tensor::randn(0f32, 1.0, policy.action.shape(), &Device::Cpu).unwrap();
            // The log-std's head too, where there is one.
            let loss = |action: &Tensor, log_std: Option<Tensor>| {
                let mut l = (action * &r).unwrap().sum_all().unwrap();
                if let Some(log_std) = log_std {
                    l = (l + log_std.sum_all().unwrap()).unwrap();
                }
                l.backward().unwrap()
            };
            let gf = loss(&step(&full.action), full.log_std.as_ref().map(step));
            let gp = loss(&policy.action, policy.log_std.clone());
            assert_same_gradients(&what, &varmap, &gf, &gp);
        }
    }
}
