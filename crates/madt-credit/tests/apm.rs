//! The APM's arithmetic: a hand-computed example, permutation equivariance, zero advantage
//! for uniform attention with Q = V, bounded weights, the running tracker.

use candle_core::{Device, Tensor};
use madt_credit::{
    ContributionTracker, JointLayout, advantage, alpha, alpha_last_step, contributions,
    loss_weights,
};

fn attention_with(rows: &[(usize, usize, f32)], layout: &JointLayout) -> Tensor {
    let l = layout.tokens();
    let mut a = vec![0f32; l * l];
    for &(q, k, v) in rows {
        a[q * l + k] = v;
    }
    Tensor::from_vec(a, (1, 1, l, l), &Device::Cpu).unwrap()
}

#[test]
fn hand_computed_example() {
    // K = 1 step, N = 2 agents, RTG and STG: tokens [R, S, o1, a1, o2, a2, R', S'].
    let layout = JointLayout {
        cond_tokens: 2,
        n_agents: 2,
        steps: 1,
    };
    assert_eq!(
        (
            layout.tokens(),
            layout.action(0, 0),
            layout.action(0, 1),
            layout.value_query(1)
        ),
        (8, 3, 5, 7)
    );
    let attn = attention_with(&[(7, 3, 0.3), (7, 5, 0.1), (7, 0, 0.6)], &layout);
    let a = alpha(&attn, &layout).unwrap();
    let v = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(
        (v[0] - 0.75).abs() < 1e-6 && (v[1] - 0.25).abs() < 1e-6,
        "{v:?}"
    );
    let q = Tensor::new(&[[[2.0f32, 1.0]]], &Device::Cpu).unwrap();
    let value = Tensor::new(&[[1.0f32]], &Device::Cpu).unwrap();
    let adv = advantage(&a, &q, &value).unwrap();
    let adv_v = adv.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!((adv_v[0] - 0.75).abs() < 1e-6 && adv_v[1].abs() < 1e-6);
    let mask = Tensor::new(&[[1.0f32]], &Device::Cpu).unwrap();
    let c = contributions(&adv, &mask)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!((c[0] - 0.75).abs() < 1e-6);
    let w = loss_weights(&adv, 0.5, 2.0)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(
        (w[0] - 2.0).abs() < 1e-5,
        "exp(1.5) is clipped to w_max: {w:?}"
    );
    assert!((w[1] - 1.0).abs() < 1e-6);
    assert!(loss_weights(&adv, 0.0, 2.0).is_err());
}

#[test]
fn the_last_step_from_the_last_queries_is_alphas_last_step() {
    // K = 2 steps, N = 2 agents: [R, S, o1, a1, o2, a2] x 2, R', S' (14 tokens).
    let layout = JointLayout {
        cond_tokens: 2,
        n_agents: 2,
        steps: 2,
    };
    let l = layout.tokens();
    // Two heads, every query row a distinct causal distribution.
    let mut a = vec![0f32; 2 * l * l];
    for h in 0..2 {
        for q in 0..l {
            let row: Vec<f32> = (0..=q)
                .map(|k| 1.0 + ((h + 3 * q + 7 * k) % 5) as f32)
                .collect();
            let total: f32 = row.iter().sum();
            for (k, v) in row.iter().enumerate() {
                a[(h * l + q) * l + k] = v / total;
            }
        }
    }
    let attn = Tensor::from_vec(a, (1, 2, l, l), &Device::Cpu).unwrap();
    let full = alpha(&attn, &layout)
        .unwrap()
        .narrow(1, 1, 1)
        .unwrap()
        .squeeze(1)
        .unwrap();
    for queries in [1, 8, l] {
        let tail = attn.narrow(2, l - queries, queries).unwrap();
        let last = alpha_last_step(&tail, &layout).unwrap();
        let gap = (&last - &full).unwrap().abs().unwrap().max_all().unwrap();
        assert!(gap.to_scalar::<f32>().unwrap() < 1e-7, "{queries} queries");
    }
    // The first agent's action of the last step (position 9) against the second's (11),
    // from the last token (13): head 0 weights 1 + (39 + 63) % 5 = 3 and 1 + (39 + 77) % 5
    // = 2, head 1 weights 4 and 3, over the same totals within each head.
    let last = alpha_last_step(&attn, &layout)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let (t0, t1): (f32, f32) = (
        (0..14).map(|k| 1.0 + ((39 + 7 * k) % 5) as f32).sum(),
        (0..14).map(|k| 1.0 + ((1 + 39 + 7 * k) % 5) as f32).sum(),
    );
    let (m0, m1) = ((3.0 / t0 + 4.0 / t1) / 2.0, (2.0 / t0 + 3.0 / t1) / 2.0);
    let expected = [m0 / (m0 + m1), m1 / (m0 + m1)];
    assert!(
        (last[0][0] - expected[0]).abs() < 1e-6 && (last[0][1] - expected[1]).abs() < 1e-6,
        "{last:?} vs {expected:?}"
    );
    let wrong = attn.narrow(3, 0, l - 1).unwrap();
    assert!(
        alpha_last_step(&wrong, &layout).is_err(),
        "keys of another layout"
    );
}

#[test]
fn permuting_agents_permutes_alpha() {
    let layout = JointLayout {
        cond_tokens: 2,
        n_agents: 3,
        steps: 2,
    };
    let l = layout.tokens();
    let attn: Vec<f32> = (0..2 * l * l)
        .map(|i| ((i * 7919) % 101) as f32 / 101.0)
        .collect();
    let attn = Tensor::from_vec(attn, (1, 2, l, l), &Device::Cpu).unwrap();
    let a = alpha(&attn, &layout)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    // Swap the key columns of agents 0 and 2 at every step.
    let mut v = attn.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for h in 0..2 {
        for q in 0..l {
            for t in 0..2 {
                let (x, y) = (layout.action(t, 0), layout.action(t, 2));
                v.swap(h * l * l + q * l + x, h * l * l + q * l + y);
            }
        }
    }
    let swapped = Tensor::from_vec(v, (1, 2, l, l), &Device::Cpu).unwrap();
    let b = alpha(&swapped, &layout)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for t in 0..2 {
        assert!(
            (a[t * 3] - b[t * 3 + 2]).abs() < 1e-6 && (a[t * 3 + 1] - b[t * 3 + 1]).abs() < 1e-6
        );
    }
    for t in 0..2 {
        assert!(
            (a[t * 3..t * 3 + 3].iter().sum::<f32>() - 1.0).abs() < 1e-5,
            "alpha sums to 1 over agents"
        );
    }
}

#[test]
fn uniform_attention_and_q_equal_v_give_zero_advantage() {
    let layout = JointLayout {
        cond_tokens: 1,
        n_agents: 4,
        steps: 3,
    };
    let l = layout.tokens();
    let attn = Tensor::full(1.0f32 / l as f32, (2, 1, l, l), &Device::Cpu).unwrap();
    let a = alpha(&attn, &layout).unwrap();
    let uniform = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(uniform.iter().all(|x| (x - 0.25).abs() < 1e-6));
    let v = Tensor::full(3.0f32, (2, 3), &Device::Cpu).unwrap();
    let q = Tensor::full(3.0f32, (2, 3, 4), &Device::Cpu).unwrap();
    let adv = advantage(&a, &q, &v).unwrap();
    assert_eq!(
        adv.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
    assert!(advantage(&a, &v, &v).is_err());
}

#[test]
fn the_tracker_orders_by_running_contribution() {
    let mut t = ContributionTracker::new(3);
    t.update(&[0.1, 0.5, -0.2]).unwrap();
    t.update(&[0.3, -0.4, 0.0]).unwrap();
    assert_eq!(t.order().unwrap().as_slice(), &[0, 1, 2]);
    assert!(t.update(&[0.0, f32::NAN, 0.0]).is_err());
    assert!(t.update(&[0.0]).is_err());
    t.reset();
    assert_eq!(t.contributions(), &[0.0, 0.0, 0.0]);
}
