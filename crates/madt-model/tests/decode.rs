//! Incremental decoding with the KV cache equals the uncached forward, before and after the
//! window slides.

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::{VarBuilder, VarMap};
use madt_model::{
    ActionInput, ActionKind, AgentMode, DecisionTransformer, DtConfig, DtInput, DtTask, Kernels,
    decision_transformer,
};

fn close(a: &Tensor, b: &Tensor) -> bool {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
        < 1e-4
}

/// A discrete-action model with `K = k`, `N = n` agents, observations of `o`, `a` actions and
/// `s` safety kinds.
fn discrete_model(
    (k, n, o, a, s): (usize, usize, usize, usize, usize),
    mode: AgentMode,
) -> (DecisionTransformer, VarMap) {
    let config = DtConfig {
        d_model: 16,
        n_layers: 2,
        n_heads: 2,
        context_len: k,
        max_timestep: 40,
        agent_mode: mode,
        ..DtConfig::so2_base()
    };
    let task = DtTask {
        n_agents: n,
        obs_dim: o,
        action: ActionKind::Discrete { n: a },
        n_safety: s,
    };
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = decision_transformer(&config, &task, vb).unwrap();
    (model, varmap)
}

#[test]
fn cached_decoding_matches_the_full_forward() {
    let dev = Device::Cpu;
    let (k, n, o, a, s) = (3usize, 3usize, 4usize, 5usize, 2usize);
    let steps = 5; // beyond K: the window slides twice
    for mode in [AgentMode::Joint, AgentMode::Independent] {
        let (model, _) = discrete_model((k, n, o, a, s), mode);
        let obs = Tensor::randn(0f32, 1.0, (1, steps, n, o), &dev).unwrap();
        let actions = Tensor::from_vec(
            (0..steps * n)
                .map(|i| (i * 3 % a) as u32)
                .collect::<Vec<_>>(),
            (1, steps, n),
            &dev,
        )
        .unwrap();
        let rtg = Tensor::randn(0f32, 1.0, (1, steps), &dev).unwrap();
        let stg = Tensor::rand(0f32, 1.0, (1, steps, s), &dev).unwrap();
        let order = [2u32, 0, 1];
        let mut decoder = model.decoder(&dev);
        for t in 0..steps {
            let value = decoder
                .begin_step(
                    rtg.i((0, t)).unwrap().to_scalar().unwrap(),
                    &stg.i((0, t)).unwrap().to_vec1().unwrap(),
                    t as u32,
                )
                .unwrap();
            // The uncached forward on the last K steps ending at t.
            let first = (t + 1).saturating_sub(k);
            let len = t + 1 - first;
            let window = |x: &Tensor| x.narrow(1, first, len).unwrap().contiguous().unwrap();
            let timesteps = Tensor::from_vec(
                (first as u32..=t as u32).collect::<Vec<_>>(),
                (1, len),
                &dev,
            )
            .unwrap();
            let (wo, wa, wr, ws) = (window(&obs), window(&actions), window(&rtg), window(&stg));
            let next_rtg = Tensor::zeros(1, DType::F32, &dev).unwrap();
            let next_stg = Tensor::zeros((1, s), DType::F32, &dev).unwrap();
            let ids = Tensor::new(&[order], &dev).unwrap();
            let full = model
                .forward(
                    &DtInput {
                        obs: &wo,
                        actions: &wa,
                        rtg: &wr,
                        stg: &ws,
                        timesteps: &timesteps,
                        next_rtg: &next_rtg,
                        next_stg: &next_stg,
                        agent_ids: &ids,
                    },
                    Kernels::Fused,
                    false,
                )
                .unwrap();
            assert!(
                close(&value, &full.value.i((0, len - 1)).unwrap()),
                "{mode:?} step {t}: value"
            );
            // The APM credit of the previous step: the uncached forward on the steps before t,
            // with step t's conditioning as the query after the window.
            match (mode, decoder.credit()) {
                (AgentMode::Joint, Some(credit)) => {
                    let len = t - (t + 1).saturating_sub(k);
                    let first = t - len;
                    let w = |x: &Tensor| x.narrow(1, first, len).unwrap().contiguous().unwrap();
                    let ts = Tensor::from_vec(
                        (first as u32..t as u32).collect::<Vec<_>>(),
                        (1, len),
                        &dev,
                    )
                    .unwrap();
                    let (wo, wa, wr, ws) = (w(&obs), w(&actions), w(&rtg), w(&stg));
                    let next_rtg = rtg.i((.., t)).unwrap().contiguous().unwrap();
                    let next_stg = stg.i((.., t)).unwrap().contiguous().unwrap();
                    let ids = Tensor::new(&[order], &dev).unwrap();
                    let out = model
                        .forward(
                            &DtInput {
                                obs: &wo,
                                actions: &wa,
                                rtg: &wr,
                                stg: &ws,
                                timesteps: &ts,
                                next_rtg: &next_rtg,
                                next_stg: &next_stg,
                                agent_ids: &ids,
                            },
                            Kernels::Fused,
                            true,
                        )
                        .unwrap();
                    let att = out.attention.unwrap().mean(1).unwrap(); // [1, L, L]
                    let l = att.dim(1).unwrap();
                    let row = att.i((0, l - 1)).unwrap().to_vec1::<f32>().unwrap();
                    let per_step = 2 + 2 * n;
                    let raw: Vec<f32> = (0..n)
                        .map(|p| row[(len - 1) * per_step + 2 + 2 * p + 1])
                        .collect();
                    let total: f32 = raw.iter().sum();
                    for (c, r) in credit.iter().zip(&raw) {
                        assert!(
                            (c - r / total).abs() < 1e-4,
                            "step {t}: {credit:?} vs {raw:?}"
                        );
                    }
                    assert!((credit.iter().sum::<f32>() - 1.0).abs() < 1e-4);
                }
                (AgentMode::Joint, None) => assert_eq!(t, 0, "credit exists from step 1 on"),
                (AgentMode::Independent, c) => assert!(c.is_none()),
            }
            for (pos, &agent) in order.iter().enumerate() {
                let dist = decoder
                    .observe(
                        agent as usize,
                        &obs.i((0, t, pos)).unwrap().to_vec1().unwrap(),
                    )
                    .unwrap();
                assert!(
                    close(&dist.action, &full.action.i((0, len - 1, pos)).unwrap()),
                    "{mode:?} step {t}, agent {agent}: logits"
                );
                let taken = actions.i((0, t, pos)).unwrap().to_scalar::<u32>().unwrap();
                let av = decoder
                    .act(agent as usize, ActionInput::Discrete(taken))
                    .unwrap();
                assert!(
                    close(&av.q, &full.q.i((0, len - 1, pos)).unwrap()),
                    "{mode:?} step {t}, agent {agent}: q"
                );
                assert!(
                    close(&av.cost, &full.cost.i((0, len - 1, pos)).unwrap()),
                    "{mode:?} step {t}, agent {agent}: cost"
                );
            }
        }
        assert!(decoder.act(7, ActionInput::Discrete(0)).is_err());
        assert!(decoder.act(0, ActionInput::Discrete(a as u32)).is_err());
    }
}

#[test]
fn greedy_and_sampled_actions_respect_the_mask() {
    use rand::SeedableRng;
    let dev = Device::Cpu;
    let dist = madt_model::ActionDistribution {
        action: Tensor::new(&[0.1f32, 3.0, 0.5, 2.0], &dev).unwrap(),
        log_std: None,
    };
    assert_eq!(dist.greedy(None).unwrap(), vec![1.0]);
    assert_eq!(dist.greedy(Some(&[1, 0, 1, 1])).unwrap(), vec![3.0]);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut counts = [0usize; 4];
    for _ in 0..2000 {
        counts[dist.sample(Some(&[1, 0, 1, 1]), &mut rng).unwrap()[0] as usize] += 1;
    }
    assert_eq!(counts[1], 0, "a masked action is never sampled");
    assert!(counts[3] > counts[2] && counts[2] > counts[0]);
    assert!(dist.greedy(Some(&[0, 0, 0, 0])).is_err());
    let gauss = madt_model::ActionDistribution {
        action: Tensor::new(&[1.0f32, -1.0], &dev).unwrap(),
        log_std: Some(Tensor::new(&[-20.0f32, -20.0], &dev).unwrap()),
    };
    assert_eq!(gauss.greedy(None).unwrap(), vec![1.0, -1.0]);
    let s = gauss.sample(None, &mut rng).unwrap();
    assert!((s[0] - 1.0).abs() < 1e-3 && (s[1] + 1.0).abs() < 1e-3);
}

#[test]
fn padded_decoding_matches_the_left_padded_training_window() {
    let dev = Device::Cpu;
    let (k, n, o, a, s) = (3usize, 2usize, 4usize, 5usize, 2usize);
    let (model, varmap) = discrete_model((k, n, o, a, s), AgentMode::Joint);
    madt_model::reinitialise(&varmap, 5).unwrap();
    let obs = Tensor::randn(0f32, 1.0, (1, 2, n, o), &dev).unwrap();
    let order = [1usize, 0];
    let mut decoder = model.decoder(&dev);
    decoder.pad(&order).unwrap();
    assert!(
        decoder.pad(&order).is_err(),
        "only a fresh episode is padded"
    );
    for t in 0..2usize {
        decoder.begin_step(0.5, &[1.0, 0.5], t as u32).unwrap();
        // The sampler's window ending at t: K - 1 - t padding steps of zeros, then steps 0..=t.
        let pad = k - 1 - t;
        let zeros = Tensor::zeros((1, pad, n, o), DType::F32, &dev).unwrap();
        let wo = Tensor::cat(&[&zeros, &obs.narrow(1, 0, t + 1).unwrap()], 1).unwrap();
        let wa = Tensor::zeros((1, k, n), DType::U32, &dev).unwrap();
        let rtg: Vec<f32> = (0..k).map(|i| if i < pad { 0.0 } else { 0.5 }).collect();
        let stg: Vec<f32> = (0..k)
            .flat_map(|i| if i < pad { [0.0, 0.0] } else { [1.0, 0.5] })
            .collect();
        let ts: Vec<u32> = (0..k).map(|i| i.saturating_sub(pad) as u32).collect();
        let (wr, ws) = (
            Tensor::from_vec(rtg, (1, k), &dev).unwrap(),
            Tensor::from_vec(stg, (1, k, s), &dev).unwrap(),
        );
        let ts = Tensor::from_vec(ts, (1, k), &dev).unwrap();
        let (nr, ns) = (
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
            Tensor::zeros((1, s), DType::F32, &dev).unwrap(),
        );
        let ids = Tensor::new(&[[1u32, 0]], &dev).unwrap();
        let full = model
            .forward(
                &DtInput {
                    obs: &wo,
                    actions: &wa,
                    rtg: &wr,
                    stg: &ws,
                    timesteps: &ts,
                    next_rtg: &nr,
                    next_stg: &ns,
                    agent_ids: &ids,
                },
                Kernels::Fused,
                false,
            )
            .unwrap();
        for (pos, &agent) in order.iter().enumerate() {
            let dist = decoder
                .observe(agent, &obs.i((0, t, pos)).unwrap().to_vec1().unwrap())
                .unwrap();
            assert!(
                close(&dist.action, &full.action.i((0, k - 1, pos)).unwrap()),
                "step {t}, agent {agent}"
            );
            decoder.act(agent, ActionInput::Discrete(0)).unwrap();
        }
    }
}
