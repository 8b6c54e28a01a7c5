//! The APM's arithmetic: a hand-computed example, permutation equivariance, zero advantage
//! for uniform attention with Q = V, bounded weights, the running tracker.

use candle_core::{Device, Tensor};
use madt_credit::{
    ContributionTracker, JointLayout, advantage, alpha, contributions, loss_weights,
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
