//! The window sampler: boundaries, padding, RTG/STG labels, shuffling, weighting.

mod common;

use madt_data::{Batch, BudgetLabels, DataError, Dataset, SamplerConfig, Weighting, WindowSampler};
use madt_envs::seed::SplitMix64;
use madt_safety::{SafetySpec, relabel};

fn dataset(name: &str) -> (Dataset, common::Scratch) {
    let (env, episodes) = common::episodes("3m", 12, 5);
    let dir = common::tempdir(name);
    common::write(&dir, &env, &episodes, 1 << 30);
    (Dataset::open(&dir).unwrap(), dir)
}

fn budget() -> SafetySpec {
    SafetySpec::new([
        ("unit_lost", 2.0),
        ("resource_waste", 1.0),
        ("dangerous_area", 3.0),
        ("exposed_low_health", 2.0),
    ])
    .unwrap()
}

#[test]
fn windows_respect_episodes_and_carry_exact_labels() {
    let (data, _dir) = dataset("labels");
    let spec = budget();
    let config = SamplerConfig {
        context_len: 8,
        batch_size: 16,
        rtg_scale: 0.5,
        weighting: Weighting::Uniform,
        relabel: None,
        budget_labels: BudgetLabels::Fixed,
    };
    let sampler = WindowSampler::new(&data, &spec, config).unwrap();
    let (k, s) = (8, 4);
    let mut batch = Batch::default();
    let order = sampler.epoch(3, 0);
    assert_eq!(order.len(), data.steps());
    let mut sorted = order.clone();
    sorted.sort();
    assert_eq!(
        sorted,
        (0..data.steps() as u32).collect::<Vec<_>>(),
        "an epoch visits every window once"
    );
    for chunk in order.chunks(16).take(20) {
        sampler.fill(chunk, &mut batch);
        for (slot, &end) in chunk.iter().enumerate() {
            let end = end as usize;
            let r = *data
                .episode_ranges()
                .iter()
                .find(|r| r.start <= end && end < r.start + r.len)
                .unwrap();
            let real = (end + 1 - r.start).min(k);
            let mask = &batch.mask[slot * k..(slot + 1) * k];
            assert!(
                mask[..k - real].iter().all(|&m| m == 0.0)
                    && mask[k - real..].iter().all(|&m| m == 1.0),
                "left padding"
            );
            let labels = relabel(
                &spec,
                &data.columns().violations[r.start * s..(r.start + r.len) * s],
            )
            .unwrap();
            let normalised = labels.normalised(&spec);
            for j in 0..real {
                let t = end + 1 - real + j; // global step
                let row = slot * k + k - real + j;
                assert_eq!(batch.timesteps[row] as usize, t - r.start);
                let rtg: f32 = data.columns().reward[t..r.start + r.len].iter().sum();
                assert!((batch.rtg[row] - 0.5 * rtg).abs() < 1e-4);
                let local = t - r.start;
                assert_eq!(
                    &batch.stg[row * s..(row + 1) * s],
                    &normalised[local * s..(local + 1) * s]
                );
                for q in 0..s {
                    let prior = spec.limits()[q] - labels.at(local)[q];
                    assert!((batch.prior_cost[row * s + q] - prior).abs() < 1e-5);
                }
                assert_eq!(batch.reward[row], data.columns().reward[t]);
            }
            for row in slot * k..slot * k + k - real {
                assert_eq!(batch.rtg[row], 0.0);
                assert!(
                    batch.obs[row * 3 * 30..(row + 1) * 3 * 30]
                        .iter()
                        .all(|&x| x == 0.0)
                );
            }
            // The conditioning of the next step: STG after the last step at an episode's end.
            if end + 1 == r.start + r.len {
                assert_eq!(batch.next_rtg[slot], 0.0);
                for q in 0..s {
                    let v = spec.limits()[q] as f64;
                    let expected = ((v - labels.episode_cost()[q]) / v) as f32;
                    assert_eq!(batch.next_stg[slot * s + q], expected);
                }
            } else {
                let local = end + 1 - r.start;
                assert_eq!(
                    &batch.next_stg[slot * s..(slot + 1) * s],
                    &normalised[local * s..(local + 1) * s]
                );
            }
        }
    }
    assert_eq!(sampler.epoch(3, 0), order, "same seed, same order");
    assert_ne!(sampler.epoch(3, 1), order);
}

#[test]
fn budget_weighting_prefers_safe_episodes() {
    let (data, _dir) = dataset("weights");
    let spec = budget();
    let mean_cost = |weighting| {
        let config = SamplerConfig {
            context_len: 4,
            batch_size: 64,
            rtg_scale: 1.0,
            weighting,
            relabel: None,
            budget_labels: BudgetLabels::Fixed,
        };
        let sampler = WindowSampler::new(&data, &spec, config).unwrap();
        let mut rng = SplitMix64::new(0);
        let mut batch = Batch::default();
        let mut total = 0.0;
        for _ in 0..50 {
            sampler.sample(&mut rng, &mut batch);
            // prior + cost-to-go = the episode's cost, at every real step
            let s = 4;
            for row in 0..64 * 4 {
                if batch.mask[row] == 1.0 {
                    total += (0..s)
                        .map(|q| {
                            f64::from(batch.prior_cost[row * s + q] + batch.cost_to_go[row * s + q])
                                / f64::from(spec.limits()[q])
                        })
                        .sum::<f64>();
                }
            }
        }
        total
    };
    assert!(mean_cost(Weighting::Budget { floor: 0.01 }) < mean_cost(Weighting::Uniform));
}

#[test]
fn bad_settings_are_errors() {
    let (data, _dir) = dataset("settings");
    let zero = SamplerConfig {
        context_len: 0,
        ..SamplerConfig::default()
    };
    assert!(matches!(
        WindowSampler::new(&data, &budget(), zero),
        Err(DataError::InvalidConfig(_))
    ));
    let other = SafetySpec::new([("velocity", 1.0)]).unwrap();
    assert!(matches!(
        WindowSampler::new(&data, &other, SamplerConfig::default()),
        Err(DataError::InvalidConfig(_))
    ));
    let floor = SamplerConfig {
        weighting: Weighting::Return { floor: -1.0 },
        ..SamplerConfig::default()
    };
    assert!(matches!(
        WindowSampler::new(&data, &budget(), floor),
        Err(DataError::InvalidConfig(_))
    ));
}

#[test]
fn pareto_relabelling_targets_the_best_safe_episode() {
    let (data, _dir) = dataset("pareto");
    let spec = budget();
    let relabel = madt_data::ParetoRelabel {
        fraction: 1.0,
        return_margin: 0.5,
        seed: 3,
    };
    let config = SamplerConfig {
        context_len: 4,
        batch_size: 8,
        rtg_scale: 1.0,
        weighting: Weighting::Uniform,
        relabel: Some(relabel),
        budget_labels: BudgetLabels::Fixed,
    };
    let sampler = WindowSampler::new(&data, &spec, config).unwrap();
    let copies = sampler.relabelled();
    assert_eq!(copies.len(), data.len());
    let s = 4;
    let returns: Vec<f64> = data
        .episode_ranges()
        .iter()
        .map(|r| {
            data.columns().reward[r.start..r.start + r.len]
                .iter()
                .map(|x| f64::from(*x))
                .sum()
        })
        .collect();
    let costs: Vec<f64> = data
        .episode_ranges()
        .iter()
        .map(|r| {
            let v = &data.columns().violations[r.start * s..(r.start + r.len) * s];
            (0..s)
                .map(|k| {
                    v.iter()
                        .skip(k)
                        .step_by(s)
                        .map(|x| f64::from(*x))
                        .sum::<f64>()
                        / f64::from(spec.limits()[k])
                })
                .sum()
        })
        .collect();
    let mut batch = Batch::default();
    let mut label_start = data.steps();
    for copy in copies {
        let b = copy.base;
        // No real episode is cheaper and better than the one a copy links to.
        assert!(!(0..data.len()).any(|e| costs[e] <= costs[b] && returns[e] > returns[b] + 1e-9));
        assert!(copy.target_return >= returns[b] - 1e-9 && copy.budget_scale >= 1.0);
        // The copy's first window starts its return-to-go at the target.
        sampler.fill(&[label_start as u32], &mut batch);
        assert!(
            (f64::from(batch.rtg[3]) - copy.target_return).abs() < 1e-3,
            "{} vs {}",
            batch.rtg[3],
            copy.target_return
        );
        // Its STG is the base's under budgets scaled by budget_scale.
        let v = spec.limits()[0] as f64 * copy.budget_scale;
        assert!((f64::from(batch.stg[3 * s]) - 1.0).abs() < 1e-6 && v > 0.0);
        label_start += data.episode_ranges()[b].len;
    }
    assert_eq!(sampler.windows(), label_start);
}

#[test]
fn hindsight_budgets_count_down_from_each_episodes_own_cost() {
    let (data, _dir) = dataset("hindsight");
    let spec = budget();
    let config = SamplerConfig {
        context_len: 1,
        batch_size: 1,
        budget_labels: BudgetLabels::Hindsight,
        ..SamplerConfig::default()
    };
    let sampler = WindowSampler::new(&data, &spec, config).unwrap();
    let s = spec.len();
    let mut batch = Batch::default();
    let mut distinct_first = std::collections::BTreeSet::new();
    for r in data.episode_ranges() {
        let violations = &data.columns().violations[r.start * s..(r.start + r.len) * s];
        let cost = relabel(&spec, violations).unwrap().episode_cost().to_vec();
        // The first step's token is C / V, the last step's next token 0 (all spent).
        sampler.fill(&[r.start as u32], &mut batch);
        for (q, (c, v)) in cost.iter().zip(spec.limits()).enumerate() {
            assert!((f64::from(batch.stg[q]) - c / f64::from(*v)).abs() < 1e-6);
            assert_eq!(batch.prior_cost[q], 0.0);
        }
        distinct_first.insert(batch.stg.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        let last = (r.start + r.len - 1) as u32;
        sampler.fill(&[last], &mut batch);
        assert!(
            batch.next_stg.iter().all(|x| x.abs() < 1e-6),
            "{:?}",
            batch.next_stg
        );
    }
    assert!(
        distinct_first.len() > 1,
        "episodes differ in cost, so do their first tokens"
    );
}
