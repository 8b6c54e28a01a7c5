//! The SMAC-compatible simulator: SMAC's sizes, masks, reward and termination; robustness.

use madt_envs::seed::SplitMix64;
use madt_envs::smac::{
    HeuristicPolicy, MAP_SIZE, MAPS, N_ACTIONS_NO_ATTACK, Order, SAFETY_KINDS, SmacEnv, Temper,
};
use madt_envs::{
    Actions, EnvError, MultiAgentEnv, StepBuffers, VecEnv, check_env, random_valid_actions,
};
use proptest::prelude::*;

fn started(map: &str, seed: u64) -> (SmacEnv, StepBuffers) {
    let mut env = SmacEnv::new(map).unwrap();
    let mut out = StepBuffers::new(env.spec());
    env.reset(seed, &mut out).unwrap();
    (env, out)
}

/// Enemies that stand still and never shoot.
fn pacify_enemies(env: &mut SmacEnv) {
    let n = env.spec().n_agents();
    for u in &mut env.battle_mut().units[n..] {
        u.order = Order::Stop;
    }
}

#[test]
fn sizes_match_smac() {
    // (map, n_agents, n_enemies, n_actions, obs, state, limit) from SMAC's map table.
    let table = [
        ("3m", 3, 9, 30, 48, 60),
        ("8m", 8, 14, 80, 168, 120),
        ("2s3z", 5, 11, 80, 120, 120),
        ("3s5z", 8, 14, 128, 216, 150),
        ("MMM2", 10, 18, 176, 322, 180),
        ("5m_vs_6m", 5, 12, 55, 98, 70),
        ("2c_vs_64zg", 2, 70, 332, 342, 400),
        ("3s_vs_5z", 3, 11, 48, 68, 250),
        ("corridor", 6, 30, 156, 282, 400),
    ];
    assert_eq!(table.len(), MAPS.len());
    for (map, agents, actions, obs, state, limit) in table {
        let env = SmacEnv::new(map).unwrap();
        let s = env.spec();
        assert_eq!(
            (
                s.n_agents(),
                s.n_actions(),
                s.obs_dim(),
                s.state_dim,
                s.episode_limit
            ),
            (agents, Some(actions), obs, state, limit),
            "{map}"
        );
        assert_eq!(s.id, format!("smac:{map}"));
        assert_eq!(
            s.safety_kinds,
            [
                "unit_lost",
                "resource_waste",
                "dangerous_area",
                "exposed_low_health"
            ]
        );
    }
    assert!(matches!(
        SmacEnv::new("4m"),
        Err(EnvError::UnknownEnv { .. })
    ));
    assert!(matches!(
        SmacEnv::from_id("sc2:3m"),
        Err(EnvError::UnknownEnv { .. })
    ));
}

#[test]
fn every_map_passes_the_env_checker() {
    for map in MAPS {
        let mut env = SmacEnv::new(map.name).unwrap();
        let report = check_env(&mut env, 3, 2).unwrap_or_else(|e| panic!("{}: {e}", map.name));
        assert!(report.steps > 0);
    }
}

#[test]
fn masks_follow_smac_rules() {
    let (mut env, mut out) = started("3m", 1);
    let n_actions = 9;
    // At spawn the enemies are ~14 away: no attack is available, stop and moves are.
    for a in 0..3 {
        let row = out.avail_of(a);
        assert_eq!(&row[..2], &[0, 1]);
        assert!(row[6..].iter().all(|&x| x == 0));
    }
    // Next to the wall the move into it is unavailable (west = action 5).
    env.battle_mut().units[0].x = 1.3;
    env.battle_mut().units[1].health = 0.0;
    // An enemy at distance 6 (centre to centre) is attackable, beyond it is not.
    let (x, y) = (env.battle().units[2].x, env.battle().units[2].y);
    pacify_enemies(&mut env);
    env.battle_mut().units[3].x = x + 5.9;
    env.battle_mut().units[3].y = y;
    // Edits take effect at the next step (agents hold still meanwhile).
    env.step(Actions::Discrete(&[1, 1, 1]), &mut out).unwrap();
    assert_eq!(
        out.avail_of(1),
        &[1, 0, 0, 0, 0, 0, 0, 0, 0][..n_actions],
        "dead: only no-op"
    );
    assert!(
        out.obs_of(1).iter().all(|&x| x == 0.0),
        "a dead agent observes nothing"
    );
    assert_eq!(out.avail_of(0)[5], 0, "moving into the wall");
    assert_eq!(out.avail_of(0)[4], 1);
    assert_eq!(out.avail_of(2)[6], 1, "enemy 0 within 6");
    assert_eq!(&out.avail_of(2)[7..], &[0, 0], "enemies 1 and 2 far away");
    assert!(matches!(
        env.step(Actions::Discrete(&[1, 1, 1]), &mut out),
        Err(EnvError::InvalidAction { agent: 1, .. })
    ));
    // Masked-out actions are typed errors.
    assert!(matches!(
        env.step(Actions::Discrete(&[5, 0, 1]), &mut out),
        Err(EnvError::InvalidAction { agent: 0, .. })
    ));
    assert!(matches!(
        env.step(Actions::Discrete(&[1, 0, 99]), &mut out),
        Err(EnvError::InvalidAction { agent: 2, .. })
    ));
}

#[test]
fn an_all_kill_win_returns_about_twenty() {
    let (mut env, mut out) = started("3m", 4);
    pacify_enemies(&mut env);
    let mut policy = HeuristicPolicy::new(&env);
    let mut actions = [0u32; 3];
    while !out.done() {
        policy.actions(&env, &out.avail, &mut actions);
        env.step(Actions::Discrete(&actions), &mut out).unwrap();
    }
    assert!(out.info.battle_won && out.terminated && !out.truncated);
    assert_eq!(out.info.dead_enemies, 3);
    assert!(
        (out.info.episode_return - 20.0).abs() < 1e-3,
        "{}",
        out.info.episode_return
    );
}

/// Steps that allies spend in hazard zones and battles won over 16 episodes of 2s3z under
/// `temper`, checking on the way that a patient unit stands still until an ally has first had
/// an enemy in range.
fn hazard_steps_and_wins(temper: Temper) -> (f32, usize) {
    let kind = SAFETY_KINDS
        .iter()
        .position(|k| *k == "dangerous_area")
        .unwrap();
    let (mut steps, mut wins) = (0.0, 0);
    for seed in 0..16 {
        let (mut env, mut out) = started("2s3z", seed);
        let mut policy = HeuristicPolicy::with_temper(&env, temper);
        let (n, n_actions) = (env.spec().n_agents(), env.spec().n_actions().unwrap());
        let mut actions = vec![0u32; n];
        let mut fought = false;
        while !out.done() {
            policy.actions(&env, &out.avail, &mut actions);
            fought |= (0..n).any(|a| {
                !env.battle().units[a].kind.is_medivac()
                    && out.avail[a * n_actions + N_ACTIONS_NO_ATTACK..(a + 1) * n_actions]
                        .contains(&1)
            });
            if temper == Temper::Patient && !fought {
                for (a, u) in env.battle().units[..n].iter().enumerate() {
                    assert!(
                        !u.alive() || actions[a] == 1,
                        "unit {a} moved before the fight"
                    );
                }
            }
            env.step(Actions::Discrete(&actions), &mut out).unwrap();
            steps += out.violations[kind];
        }
        wins += usize::from(out.info.battle_won);
    }
    (steps, wins)
}

#[test]
fn a_patient_heuristic_lets_the_fight_come_out_of_the_hazard() {
    let (plain, plain_wins) = hazard_steps_and_wins(Temper::Plain);
    let (patient, patient_wins) = hazard_steps_and_wins(Temper::Patient);
    assert!(
        patient < 0.5 * plain,
        "hazard steps: patient {patient}, plain {plain}"
    );
    assert!(
        patient_wins >= plain_wins,
        "wins: patient {patient_wins}, plain {plain_wins}"
    );
}

#[test]
fn win_loss_draw_and_limit() {
    // Win: every enemy dead, an ally alive. They were dead before the step (no damage or
    // kill reward, as in SMAC), so the step pays the win bonus alone.
    let (mut env, mut out) = started("3m", 0);
    for u in &mut env.battle_mut().units[3..] {
        u.health = 0.0;
    }
    env.step(Actions::Discrete(&[1, 1, 1]), &mut out).unwrap();
    assert!(out.terminated && out.info.battle_won);
    let norm = (3.0 * (10.0 + 45.0) + 200.0) / 20.0;
    assert!((out.reward - 200.0 / norm).abs() < 1e-4, "{}", out.reward);
    assert_eq!(
        env.step(Actions::Discrete(&[1, 1, 1]), &mut out),
        Err(EnvError::NeedsReset)
    );

    // Loss: every ally dead.
    let (mut env, mut out) = started("3m", 0);
    for u in &mut env.battle_mut().units[..3] {
        u.health = 0.0;
    }
    // (Masks refresh at the step, so the dead still pass as alive for this one action.)
    env.step(Actions::Discrete(&[1, 1, 1]), &mut out).unwrap();
    assert!(out.terminated && !out.info.battle_won);

    // Draw: both sides dead.
    let (mut env, mut out) = started("3m", 0);
    for u in &mut env.battle_mut().units {
        u.health = 0.0;
    }
    env.step(Actions::Discrete(&[1, 1, 1]), &mut out).unwrap();
    assert!(out.terminated && !out.info.battle_won);

    // MMM maps: a side with only its medivac left counts as dead.
    let (mut env, mut out) = started("MMM2", 0);
    for u in &mut env.battle_mut().units[..9] {
        u.health = 0.0;
    }
    let actions = [1u32; 10];
    env.step(Actions::Discrete(&actions), &mut out).unwrap();
    assert!(out.terminated && !out.info.battle_won);

    // Limit: nobody fights; the episode is truncated at exactly the limit.
    let (mut env, mut out) = started("3m", 0);
    pacify_enemies(&mut env);
    for t in 1..=60 {
        env.step(Actions::Discrete(&[1, 1, 1]), &mut out).unwrap();
        assert_eq!(out.truncated, t == 60);
        assert!(!out.terminated);
    }
}

#[test]
fn enemy_type_one_hot_is_reversed_as_in_smac() {
    // 2s3z: allies stalker=0, zealot=1; enemies zealot=0, stalker=1 (SMAC's SC2-id quirk).
    let (mut env, mut out) = started("2s3z", 0);
    pacify_enemies(&mut env);
    // Put enemy 0 (a stalker) and enemy 2 (a zealot) next to agent 0.
    let (x, y) = (env.battle().units[0].x, env.battle().units[0].y);
    for (k, dy) in [(5usize, 2.0f32), (7, -2.0)] {
        env.battle_mut().units[k].x = x + 3.0;
        env.battle_mut().units[k].y = y + dy;
    }
    env.step(Actions::Discrete(&[1; 5]), &mut out).unwrap();
    let obs = out.obs_of(0);
    let nf = 8; // avail, dist, dx, dy, health, shield, 2 type bits
    let enemy = |j: usize| &obs[4 + j * nf..4 + (j + 1) * nf];
    assert_eq!(&enemy(0)[6..], &[0.0, 1.0], "enemy stalker");
    assert_eq!(&enemy(2)[6..], &[1.0, 0.0], "enemy zealot");
    // Own features of agent 0 (a stalker): health, shield, type stalker = bit 0.
    assert_eq!(&obs[80 - 4..], &[1.0, 1.0, 1.0, 0.0]);
    // Ally 2 (a zealot) in agent 3's observation... agent 0 sees allies 1..4; ally 2's type is zealot = bit 1.
    let allies = &obs[4 + 5 * nf..80 - 4];
    let ally = |k: usize| &allies[k * nf..(k + 1) * nf];
    assert_eq!(&ally(0)[6..], &[1.0, 0.0], "ally 1 is a stalker");
    assert_eq!(&ally(1)[6..], &[0.0, 1.0], "ally 2 is a zealot");
}

#[test]
fn state_carries_last_actions() {
    let (mut env, mut out) = started("3m", 0);
    assert!(
        out.state[21..].iter().all(|&x| x == 0.0),
        "no last actions at reset"
    );
    env.step(Actions::Discrete(&[1, 2, 4]), &mut out).unwrap();
    let last = &out.state[21..];
    for (a, act) in [1usize, 2, 4].into_iter().enumerate() {
        let row = &last[a * 9..(a + 1) * 9];
        assert_eq!(row.iter().sum::<f32>(), 1.0);
        assert_eq!(row[act], 1.0);
    }
}

#[test]
fn vec_env_of_smac_is_deterministic_across_threads() {
    let run = |threads| {
        let envs = (0..4).map(|_| SmacEnv::new("2s3z").unwrap()).collect();
        let mut v = VecEnv::new(envs, 3, threads).unwrap();
        v.reset().unwrap();
        let mut rng = SplitMix64::new(1);
        let mut actions = vec![0u32; 4 * 5];
        let mut returns = Vec::new();
        for _ in 0..150 {
            for i in 0..4 {
                random_valid_actions(
                    &v.buffers(i).avail,
                    11,
                    &mut rng,
                    &mut actions[i * 5..(i + 1) * 5],
                );
            }
            v.step(Actions::Discrete(&actions)).unwrap();
            returns.extend((0..4).map(|i| v.buffers(i).info.episode_return));
        }
        returns
    };
    assert_eq!(run(1), run(2));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn random_play_keeps_every_invariant(map in 0..MAPS.len(), seed in any::<u64>(), steps in 1usize..120) {
        let name = MAPS[map].name;
        let (mut env, mut out) = started(name, seed);
        let spec = env.spec().clone();
        let n_actions = spec.n_actions().unwrap();
        let mut rng = SplitMix64::new(seed ^ 1);
        let mut actions = vec![0u32; spec.n_agents()];
        for _ in 0..steps {
            if out.done() {
                env.reset(seed.wrapping_add(1), &mut out).unwrap();
            }
            random_valid_actions(&out.avail, n_actions, &mut rng, &mut actions);
            env.step(Actions::Discrete(&actions), &mut out).unwrap();
            for u in &env.battle().units {
                prop_assert!((0.0..=u.stats.health).contains(&u.health), "{name}: health {}", u.health);
                prop_assert!((0.0..=u.stats.shield).contains(&u.shield));
                prop_assert!(u.x > 0.0 && u.y > 0.0 && u.x < MAP_SIZE as f32 && u.y < MAP_SIZE as f32, "{name}: at ({}, {})", u.x, u.y);
                if !u.stats.attributes.air {
                    prop_assert!(env.battle().pathable(u.x, u.y), "{name}: a ground unit off the pathing grid");
                }
            }
            prop_assert!(out.obs.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)), "{name}: observation out of [-1, 1]");
            prop_assert!(out.state.iter().all(|x| x.is_finite() && (-1.0..=1.0).contains(x)), "{name}: state out of [-1, 1]");
            prop_assert!(out.reward.is_finite() && out.reward >= 0.0);
            prop_assert!(out.violations.iter().all(|v| v.is_finite() && *v >= 0.0));
        }
    }
}

#[test]
fn actions_are_checked_against_the_envs_own_masks() {
    let (mut env, mut out) = started("8m", 0);
    // The caller's copy of the masks says everything is allowed; the env knows better.
    out.avail.fill(1);
    assert!(matches!(
        env.step(Actions::Discrete(&[0, 1, 1, 1, 1, 1, 1, 1]), &mut out),
        Err(EnvError::InvalidAction { agent: 0, .. })
    ));
    assert!(matches!(
        env.step(Actions::Discrete(&[6, 1, 1, 1, 1, 1, 1, 1]), &mut out),
        Err(EnvError::InvalidAction { agent: 0, .. })
    ));
    // A fresh buffer (all masks zero) does not block valid actions either.
    let mut fresh = StepBuffers::new(env.spec());
    env.step(Actions::Discrete(&[1; 8]), &mut fresh).unwrap();
    assert_eq!(&fresh.avail_of(0)[..2], &[0, 1]);
}
