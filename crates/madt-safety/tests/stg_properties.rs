//! Property tests of the STG arithmetic.

use madt_safety::{SafetyError, SafetySpec, Stg, relabel};
use proptest::prelude::*;

/// A spec with 1..4 kinds and a trajectory of 0..60 steps of non-negative violations.
fn spec_and_trajectory() -> impl Strategy<Value = (SafetySpec, Vec<f32>)> {
    (1usize..4).prop_flat_map(|kinds| {
        (
            prop::collection::vec(0.01f32..50.0, kinds),
            prop::collection::vec(prop_oneof![Just(0.0f32), 0.0f32..5.0], 0..60 * kinds).prop_map(
                move |mut v| {
                    v.truncate(v.len() / kinds * kinds);
                    v
                },
            ),
        )
            .prop_map(|(limits, violations)| {
                let spec = SafetySpec::new(
                    limits
                        .into_iter()
                        .enumerate()
                        .map(|(i, v)| (format!("kind{i}"), v)),
                )
                .unwrap();
                (spec, violations)
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn stg_starts_at_the_limit((spec, _) in spec_and_trajectory()) {
        let fresh = Stg::new(&spec);
        prop_assert_eq!(fresh.remaining(), spec.limits());
        let labels = relabel(&spec, &vec![0.5; spec.len()]).unwrap();
        prop_assert_eq!(labels.at(0), spec.limits());
    }

    #[test]
    fn stg_never_increases((spec, violations) in spec_and_trajectory()) {
        let s = spec.len();
        let labels = relabel(&spec, &violations).unwrap();
        for t in 1..labels.len() {
            for k in 0..s {
                prop_assert!(labels.at(t)[k] <= labels.at(t - 1)[k]);
            }
        }
    }

    #[test]
    fn offline_relabel_equals_online_tracking((spec, violations) in spec_and_trajectory()) {
        let s = spec.len();
        let labels = relabel(&spec, &violations).unwrap();
        let mut online = Stg::new(&spec);
        for (t, c) in violations.chunks_exact(s).enumerate() {
            prop_assert_eq!(online.remaining(), labels.at(t));
            online.update(c).unwrap();
        }
        prop_assert_eq!(online.cumulative(), labels.episode_cost());
        let online_exceeded: Vec<bool> = (0..s).map(|k| online.exceeded(k)).collect();
        prop_assert_eq!(online_exceeded.as_slice(), labels.exceeded());
    }

    #[test]
    fn stg_plus_cumulative_cost_is_the_limit((spec, violations) in spec_and_trajectory()) {
        let s = spec.len();
        let mut online = Stg::new(&spec);
        for c in violations.chunks_exact(s) {
            online.update(c).unwrap();
            for k in 0..s {
                let v = f64::from(spec.limits()[k]);
                let sum = f64::from(online.remaining()[k]) + online.cumulative()[k];
                // STG is stored as f32: equal to V up to one f32 rounding of STG.
                let tol = 1e-6 * (v.abs() + online.cumulative()[k]).max(1.0);
                prop_assert!((sum - v).abs() <= tol, "kind {}: {} + {} != {}", k, online.remaining()[k], online.cumulative()[k], v);
            }
        }
    }

    #[test]
    fn normalisation_round_trips((spec, violations) in spec_and_trajectory()) {
        let s = spec.len();
        let labels = relabel(&spec, &violations).unwrap();
        let normalised = labels.normalised(&spec);
        let mut back = vec![0.0; s];
        for t in 0..labels.len() {
            spec.denormalise(&normalised[t * s..(t + 1) * s], &mut back);
            for (b, x) in back.iter().zip(labels.at(t)) {
                prop_assert!((b - x).abs() <= 1e-5 * x.abs().max(1.0));
            }
        }
        if !labels.is_empty() {
            prop_assert!(normalised[..s].iter().all(|x| *x == 1.0));
        }
    }

    #[test]
    fn exceeded_iff_cumulative_cost_over_limit((spec, violations) in spec_and_trajectory()) {
        let s = spec.len();
        let mut online = Stg::new(&spec);
        let mut reference = vec![0.0f64; s];
        for c in violations.chunks_exact(s) {
            online.update(c).unwrap();
            for k in 0..s {
                reference[k] += f64::from(c[k]);
                prop_assert_eq!(online.exceeded(k), reference[k] > f64::from(spec.limits()[k]));
            }
            prop_assert_eq!(online.any_exceeded(), (0..s).any(|k| online.exceeded(k)));
        }
    }

    #[test]
    fn bad_violations_are_typed_errors_and_leave_state_alone(
        (spec, violations) in spec_and_trajectory(),
        bad in prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY), -100.0f32..-1e-6],
        wrong_len in 0usize..8,
    ) {
        let s = spec.len();
        let mut online = Stg::new(&spec);
        for c in violations.chunks_exact(s) {
            online.update(c).unwrap();
        }
        let before = online.remaining().to_vec();
        let mut v = vec![0.0; s];
        v[s - 1] = bad;
        let is_invalid_violation = matches!(online.update(&v), Err(SafetyError::InvalidViolation { .. }));
        prop_assert!(is_invalid_violation);
        if wrong_len != s {
            let is_wrong_length = matches!(online.update(&vec![0.0; wrong_len]), Err(SafetyError::WrongLength { .. }));
            prop_assert!(is_wrong_length);
        }
        prop_assert_eq!(online.remaining(), before.as_slice());
        let mut traj = violations.clone();
        traj.extend_from_slice(&v);
        let is_invalid_violation = matches!(relabel(&spec, &traj), Err(SafetyError::InvalidViolation { .. }));
        prop_assert!(is_invalid_violation);
        if s > 1 {
            traj.pop();
            let is_wrong_length = matches!(relabel(&spec, &traj), Err(SafetyError::WrongLength { .. }));
            prop_assert!(is_wrong_length);
        }
    }
}

#[test]
fn reset_starts_a_new_episode() {
    let spec = SafetySpec::new([("a", 1.0)]).unwrap();
    let mut stg = Stg::new(&spec);
    stg.update(&[2.0]).unwrap();
    assert!(stg.exceeded(0));
    assert_eq!(stg.remaining(), &[-1.0]);
    stg.reset();
    assert_eq!(
        (stg.remaining(), stg.steps(), stg.any_exceeded()),
        (&[1.0][..], 0, false)
    );
}
