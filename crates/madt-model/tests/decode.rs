//! Incremental decoding with the KV cache equals the uncached forward, before and after the
//! window slides.

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::{VarBuilder, VarMap};
use madt_model::{
    ActionInput, ActionKind, AgentMode, DecisionTransformer, DtConfig, DtInput, DtTask, Kernels,
    decision_transformer,
};

/// Whether the decoder's `got` equals the uncached forward's `want` to 1e-4 (the same
/// kernels' arithmetic in another order: float rounding only).
fn close(got: &[f32], want: &Tensor) -> bool {
    let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    got.len() == want.len() && got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-4)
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

/// The uncached forward on steps `first..=last` of episode `e` (`[E, T, ...]` tensors), with
/// `next` (RTG, STG) as the conditioning after the window.
#[allow(clippy::too_many_arguments)]
fn window_forward(
    model: &DecisionTransformer,
    (obs, actions, rtg, stg): (&Tensor, &Tensor, &Tensor, &Tensor),
    e: usize,
    first: usize,
    last: usize,
    next: Option<usize>,
    order: &[u32],
    want_attention: bool,
) -> madt_model::DtOutput {
    let dev = Device::Cpu;
    let len = last + 1 - first;
    let w = |x: &Tensor| {
        x.narrow(0, e, 1)
            .unwrap()
            .narrow(1, first, len)
            .unwrap()
            .contiguous()
            .unwrap()
    };
    let timesteps = Tensor::from_vec(
        (first as u32..=last as u32).collect::<Vec<_>>(),
        (1, len),
        &dev,
    )
    .unwrap();
    let s = stg.dim(2).unwrap();
    let (next_rtg, next_stg) = match next {
        Some(t) => (
            rtg.i((e..e + 1, t)).unwrap().contiguous().unwrap(),
            stg.i((e..e + 1, t)).unwrap().contiguous().unwrap(),
        ),
        None => (
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
            Tensor::zeros((1, s), DType::F32, &dev).unwrap(),
        ),
    };
    let ids = Tensor::new(order, &dev).unwrap().unsqueeze(0).unwrap();
    let (wo, wa, wr, ws) = (w(obs), w(actions), w(rtg), w(stg));
    model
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
            want_attention,
        )
        .unwrap()
}

#[test]
fn cached_decoding_matches_the_full_forward() {
    let dev = Device::Cpu;
    let (k, n, o, a, s) = (3usize, 3usize, 4usize, 5usize, 2usize);
    let steps = 5; // beyond K: the window slides twice
    // Two episodes side by side, the second one step behind, each with its own agent order.
    let orders = [[2u32, 0, 1], [1, 2, 0]];
    let starts = [0usize, 1];
    for mode in [AgentMode::Joint, AgentMode::Independent] {
        let (model, _) = discrete_model((k, n, o, a, s), mode);
        let obs = Tensor::randn(0f32, 1.0, (2, steps, n, o), &dev).unwrap();
        let actions = Tensor::from_vec(
            (0..2 * steps * n)
                .map(|i| (i * 3 % a) as u32)
                .collect::<Vec<_>>(),
            (2, steps, n),
            &dev,
        )
        .unwrap();
        let rtg = Tensor::randn(0f32, 1.0, (2, steps), &dev).unwrap();
        let stg = Tensor::rand(0f32, 1.0, (2, steps, s), &dev).unwrap();
        let data = (&obs, &actions, &rtg, &stg);
        let mut decoder = model.decoder(2).unwrap();
        for clock in 0..steps + 1 {
            // Rows playing at this clock tick, and their own step index.
            let (rows, ts): (Vec<usize>, Vec<usize>) = (0..2)
                .filter(|&e| clock >= starts[e] && clock - starts[e] < steps)
                .map(|e| (e, clock - starts[e]))
                .unzip();
            let r_in: Vec<f32> = rows
                .iter()
                .zip(&ts)
                .map(|(&e, &t)| rtg.i((e, t)).unwrap().to_scalar().unwrap())
                .collect();
            let s_in: Vec<f32> = rows
                .iter()
                .zip(&ts)
                .flat_map(|(&e, &t)| stg.i((e, t)).unwrap().to_vec1::<f32>().unwrap())
                .collect();
            let t_in: Vec<u32> = ts.iter().map(|&t| t as u32).collect();
            let values = decoder
                .begin_step(&rows, &r_in, &s_in, &t_in)
                .unwrap()
                .to_vec();
            let fulls: Vec<_> = rows
                .iter()
                .zip(&ts)
                .map(|(&e, &t)| {
                    let first = (t + 1).saturating_sub(k);
                    window_forward(&model, data, e, first, t, None, &orders[e], false)
                })
                .collect();
            for (i, (&e, &t)) in rows.iter().zip(&ts).enumerate() {
                let len = t + 1 - (t + 1).saturating_sub(k);
                assert!(
                    close(&values[i..i + 1], &fulls[i].value.i((0, len - 1)).unwrap()),
                    "{mode:?} row {e} step {t}: value"
                );
                // The APM credit of the previous step: the uncached forward on the steps
                // before t, with step t's conditioning as the query after the window.
                match (mode, decoder.credit(e)) {
                    (AgentMode::Joint, Some(credit)) => {
                        let len = t - (t + 1).saturating_sub(k);
                        let out = window_forward(
                            &model,
                            data,
                            e,
                            t - len,
                            t - 1,
                            Some(t),
                            &orders[e],
                            true,
                        );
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
                                "row {e} step {t}: {credit:?} vs {raw:?}"
                            );
                        }
                        assert!((credit.iter().sum::<f32>() - 1.0).abs() < 1e-4);
                    }
                    (AgentMode::Joint, None) => assert_eq!(t, 0, "credit exists from step 1 on"),
                    (AgentMode::Independent, c) => assert!(c.is_none()),
                }
            }
            #[allow(clippy::needless_range_loop)] // `pos` indexes the data and both rows' orders
            for pos in 0..n {
                let agents: Vec<usize> = rows.iter().map(|&e| orders[e][pos] as usize).collect();
                let o_in: Vec<f32> = rows
                    .iter()
                    .zip(&ts)
                    .flat_map(|(&e, &t)| obs.i((e, t, pos)).unwrap().to_vec1::<f32>().unwrap())
                    .collect();
                let heads = decoder.observe(&rows, &agents, &o_in).unwrap();
                for (i, (&e, &t)) in rows.iter().zip(&ts).enumerate() {
                    let len = t + 1 - (t + 1).saturating_sub(k);
                    assert!(
                        close(
                            &heads.action[i * a..(i + 1) * a],
                            &fulls[i].action.i((0, len - 1, pos)).unwrap()
                        ),
                        "{mode:?} row {e} step {t}, position {pos}: logits"
                    );
                }
                let taken: Vec<u32> = rows
                    .iter()
                    .zip(&ts)
                    .map(|(&e, &t)| actions.i((e, t, pos)).unwrap().to_scalar::<u32>().unwrap())
                    .collect();
                let av = decoder
                    .act(&rows, &agents, ActionInput::Discrete(&taken))
                    .unwrap();
                for (i, (&e, &t)) in rows.iter().zip(&ts).enumerate() {
                    let len = t + 1 - (t + 1).saturating_sub(k);
                    let full = &fulls[i];
                    assert!(
                        close(&av.q[i..i + 1], &full.q.i((0, len - 1, pos)).unwrap()),
                        "{mode:?} row {e} step {t}, position {pos}: q"
                    );
                    assert!(
                        close(
                            &av.cost[i * s..(i + 1) * s],
                            &full.cost.i((0, len - 1, pos)).unwrap()
                        ),
                        "{mode:?} row {e} step {t}, position {pos}: cost"
                    );
                }
            }
        }
        // Bad input is an error, not a panic.
        assert!(
            decoder
                .act(&[0], &[7], ActionInput::Discrete(&[0]))
                .is_err()
        );
        assert!(
            decoder
                .act(&[0], &[0], ActionInput::Discrete(&[a as u32]))
                .is_err()
        );
        assert!(
            decoder
                .act(&[0, 0], &[0, 1], ActionInput::Discrete(&[0, 0]))
                .is_err()
        );
        assert!(
            decoder
                .act(&[2], &[0], ActionInput::Discrete(&[0]))
                .is_err()
        );
        assert!(decoder.observe(&[0], &[0], &[0.0; 3]).is_err());
        assert!(decoder.begin_step(&[0], &[0.0], &[0.0], &[0]).is_err());
        assert!(
            decoder
                .act(&[0], &[0], ActionInput::Continuous(&[0.0]))
                .is_err()
        );
    }
}

#[test]
fn continuous_heads_match_the_full_forward() {
    let dev = Device::Cpu;
    let (k, n, o, dim, s) = (2usize, 2usize, 3usize, 2usize, 1usize);
    let config = DtConfig {
        d_model: 16,
        n_layers: 2,
        n_heads: 2,
        context_len: k,
        max_timestep: 10,
        ..DtConfig::so2_base()
    };
    let task = DtTask {
        n_agents: n,
        obs_dim: o,
        action: ActionKind::Continuous { dim },
        n_safety: s,
    };
    let varmap = VarMap::new();
    let model = decision_transformer(
        &config,
        &task,
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
    )
    .unwrap();
    madt_model::reinitialise_with(&varmap, 3, |_, _| 0.3).unwrap();
    let steps = 3;
    let obs = Tensor::randn(0f32, 1.0, (1, steps, n, o), &dev).unwrap();
    let actions = Tensor::randn(0f32, 1.0, (1, steps, n, dim), &dev).unwrap();
    let rtg = Tensor::randn(0f32, 1.0, (1, steps), &dev).unwrap();
    let stg = Tensor::rand(0f32, 1.0, (1, steps, s), &dev).unwrap();
    let order = [1u32, 0];
    let mut decoder = model.decoder(1).unwrap();
    for t in 0..steps {
        let rt = rtg.i((0, t)).unwrap().to_scalar::<f32>().unwrap();
        let st = stg.i((0, t)).unwrap().to_vec1::<f32>().unwrap();
        decoder.begin_step(&[0], &[rt], &st, &[t as u32]).unwrap();
        let first = (t + 1).saturating_sub(k);
        let full = window_forward(
            &model,
            (&obs, &actions, &rtg, &stg),
            0,
            first,
            t,
            None,
            &order,
            false,
        );
        let len = t + 1 - first;
        for (pos, &agent) in order.iter().enumerate() {
            let ob = obs.i((0, t, pos)).unwrap().to_vec1::<f32>().unwrap();
            let heads = decoder.observe(&[0], &[agent as usize], &ob).unwrap();
            assert!(
                close(heads.action, &full.action.i((0, len - 1, pos)).unwrap()),
                "mean"
            );
            let log_std = full.log_std.as_ref().unwrap().i((0, len - 1, pos)).unwrap();
            assert!(close(heads.log_std.unwrap(), &log_std), "log-std");
            let taken = actions.i((0, t, pos)).unwrap().to_vec1::<f32>().unwrap();
            let av = decoder
                .act(&[0], &[agent as usize], ActionInput::Continuous(&taken))
                .unwrap();
            assert!(close(av.q, &full.q.i((0, len - 1, pos)).unwrap()), "q");
        }
    }
}

#[test]
fn padded_decoding_matches_the_left_padded_training_window() {
    let dev = Device::Cpu;
    let (k, n, o, a, s) = (3usize, 2usize, 4usize, 5usize, 2usize);
    let (model, varmap) = discrete_model((k, n, o, a, s), AgentMode::Joint);
    madt_model::reinitialise(&varmap, 5).unwrap();
    let obs = Tensor::randn(0f32, 1.0, (1, 2, n, o), &dev).unwrap();
    let order = [1usize, 0];
    let mut decoder = model.decoder(1).unwrap();
    decoder.pad(&[0], &order).unwrap();
    assert!(
        decoder.pad(&[0], &order).is_err(),
        "only a fresh episode is padded"
    );
    for t in 0..2usize {
        decoder
            .begin_step(&[0], &[0.5], &[1.0, 0.5], &[t as u32])
            .unwrap();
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
            let ob = obs.i((0, t, pos)).unwrap().to_vec1::<f32>().unwrap();
            let heads = decoder.observe(&[0], &[agent], &ob).unwrap();
            assert!(
                close(heads.action, &full.action.i((0, k - 1, pos)).unwrap()),
                "step {t}, agent {agent}"
            );
            decoder
                .act(&[0], &[agent], ActionInput::Discrete(&[0]))
                .unwrap();
        }
    }
}

#[test]
fn decoding_gives_the_same_bits_on_one_thread_and_two() {
    // Nine episodes: the passes run in groups of four, four and one.
    let (k, n, o, a, s) = (3usize, 3usize, 4usize, 5usize, 2usize);
    let (model, _vars) = discrete_model((k, n, o, a, s), AgentMode::Joint);
    let rows: Vec<usize> = (0..9).collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut decoder = model.decoder(rows.len()).unwrap();
            let orders: Vec<usize> = rows.iter().flat_map(|_| 0..n).collect();
            decoder.pad(&rows, &orders).unwrap();
            let mut seen = Vec::new();
            for t in 0..5u32 {
                // Beyond K steps: the windows slide and their caches are rebuilt.
                let x = |r: usize, j: usize| ((r * 31 + j * 7 + t as usize * 13) as f32).sin();
                let rtg: Vec<f32> = rows.iter().map(|&r| x(r, 0)).collect();
                let stg: Vec<f32> = rows
                    .iter()
                    .flat_map(|&r| (0..s).map(move |j| x(r, j + 1)))
                    .collect();
                let timesteps = vec![t; rows.len()];
                seen.extend_from_slice(decoder.begin_step(&rows, &rtg, &stg, &timesteps).unwrap());
                for agent in 0..n {
                    let agents = vec![agent; rows.len()];
                    let obs: Vec<f32> = rows
                        .iter()
                        .flat_map(|&r| (0..o).map(move |j| x(r, 10 + agent * o + j)))
                        .collect();
                    seen.extend_from_slice(decoder.observe(&rows, &agents, &obs).unwrap().action);
                    let actions: Vec<u32> =
                        rows.iter().map(|&r| ((r + agent) % a) as u32).collect();
                    let out = decoder
                        .act(&rows, &agents, ActionInput::Discrete(&actions))
                        .unwrap();
                    seen.extend_from_slice(out.q);
                    seen.extend_from_slice(out.cost);
                }
            }
            seen.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        })
    };
    assert_eq!(run(1), run(2));
}
