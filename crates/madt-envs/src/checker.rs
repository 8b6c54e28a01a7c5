//! An environment checker, like Gymnasium's `check_env`: runs any [`MultiAgentEnv`] through
//! the contract this crate promises and reports the first breach.

use rand::SeedableRng;

use crate::seed::SplitMix64;
use crate::{Actions, EnvError, MultiAgentEnv, StepBuffers, random_valid_actions};

/// What a passing check saw.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    /// Episodes run to their end.
    pub episodes: usize,
    /// Steps taken in all.
    pub steps: usize,
}

/// Runs `episodes` episodes of random valid actions (uniform over the mask, or uniform in the
/// box) and checks: the spec is valid; buffers for another spec are refused; `reset` with the
/// same seed reproduces observations, state and masks exactly, and a whole episode too;
/// every observation, state, reward and violation is finite, violations are `>= 0`; every
/// alive discrete agent has an available action; `info` accumulates reward and violations;
/// episodes end by the limit (`truncated` only there); stepping after the end, wrong action
/// counts and masked-out actions are errors.
pub fn check_env<E: MultiAgentEnv>(
    env: &mut E,
    seed: u64,
    episodes: usize,
) -> Result<CheckReport, String> {
    let spec = env.spec().clone();
    spec.validate().map_err(|e| e.to_string())?;
    let mut bad_spec = spec.clone();
    bad_spec.state_dim += 1;
    if env.reset(seed, &mut StepBuffers::new(&bad_spec)).is_ok() {
        return Err("reset accepted buffers built for another spec".into());
    }
    let mut rng = SplitMix64::seed_from_u64(seed);
    let mut out = StepBuffers::new(&spec);
    let mut replay = StepBuffers::new(&spec);
    let n = spec.n_agents();
    let mut discrete = vec![0u32; n];
    let mut continuous = vec![0.0f32; spec.joint_action_len()];
    let mut steps = 0;
    for episode in 0..episodes {
        let episode_seed = crate::seed::derive_seed(seed, 0, episode as u64);
        env.reset(episode_seed, &mut out)
            .map_err(|e| e.to_string())?;
        env.reset(episode_seed, &mut replay)
            .map_err(|e| e.to_string())?;
        if out != replay {
            return Err(format!(
                "episode {episode}: two resets with one seed differ"
            ));
        }
        check_buffers(&spec, &out, 0)?;
        let mut trajectory = Vec::new();
        let (mut ret, mut cost) = (0.0f64, vec![0.0f64; spec.n_safety()]);
        for t in 1..=spec.episode_limit {
            let actions = match spec.n_actions() {
                Some(n_actions) => {
                    random_valid_actions(&out.avail, n_actions, &mut rng, &mut discrete);
                    Actions::Discrete(&discrete)
                }
                None => {
                    crate::random_box_actions(&spec, &mut rng, &mut continuous);
                    Actions::Continuous(&continuous)
                }
            };
            trajectory.push(match actions {
                Actions::Discrete(a) => a.iter().map(|&x| x as f32).collect::<Vec<_>>(),
                Actions::Continuous(a) => a.to_vec(),
            });
            env.step(actions, &mut out)
                .map_err(|e| format!("episode {episode}, step {t}: {e}"))?;
            steps += 1;
            check_buffers(&spec, &out, t)?;
            ret += f64::from(out.reward);
            for (c, v) in cost.iter_mut().zip(&out.violations) {
                *c += f64::from(*v);
            }
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1.0);
            if out.info.episode_step != t
                || !close(out.info.episode_return, ret)
                || !cost
                    .iter()
                    .zip(&out.info.episode_cost)
                    .all(|(a, b)| close(*a, *b))
            {
                return Err(format!(
                    "episode {episode}, step {t}: info does not accumulate the steps' reward and violations"
                ));
            }
            if out.truncated && (out.terminated || t < spec.episode_limit) {
                return Err(format!(
                    "episode {episode}, step {t}: truncated before the limit or together with terminated"
                ));
            }
            if out.done() {
                break;
            }
        }
        if !out.done() {
            return Err(format!(
                "episode {episode}: no end flag at the episode limit"
            ));
        }
        if !matches!(
            env.step(actions_like(&spec, &discrete, &continuous), &mut out),
            Err(EnvError::NeedsReset)
        ) {
            return Err("stepping after the episode ended was not refused with NeedsReset".into());
        }
        // Same seed, same actions: same episode, bit for bit.
        env.reset(episode_seed, &mut replay)
            .map_err(|e| e.to_string())?;
        let mut last = replay.clone();
        for a in &trajectory {
            let actions: Vec<u32> = a.iter().map(|&x| x as u32).collect();
            let step = if spec.is_discrete() {
                Actions::Discrete(&actions)
            } else {
                Actions::Continuous(a)
            };
            env.step(step, &mut last)
                .map_err(|e| format!("replay: {e}"))?;
        }
        if last != out {
            return Err(format!(
                "episode {episode}: replaying the seed and actions gave another episode"
            ));
        }
    }
    env.reset(seed, &mut out).map_err(|e| e.to_string())?;
    if env
        .step(Actions::Discrete(&vec![0; n + 1]), &mut out)
        .is_ok()
        || env.step(Actions::Continuous(&[]), &mut out).is_ok()
    {
        return Err("a joint action of the wrong size or kind was accepted".into());
    }
    if let Some(n_actions) = spec.n_actions()
        && let Some((agent, action)) = (0..n).find_map(|a| {
            (0..n_actions)
                .find(|&k| out.avail[a * n_actions + k] == 0)
                .map(|k| (a, k))
        })
    {
        random_valid_actions(&out.avail, n_actions, &mut rng, &mut discrete);
        discrete[agent] = action as u32;
        if env.step(Actions::Discrete(&discrete), &mut out).is_ok() {
            return Err(format!(
                "agent {agent}: masked-out action {action} was accepted"
            ));
        }
    }
    Ok(CheckReport { episodes, steps })
}

fn actions_like<'a>(
    spec: &crate::EnvSpec,
    discrete: &'a [u32],
    continuous: &'a [f32],
) -> Actions<'a> {
    if spec.is_discrete() {
        Actions::Discrete(discrete)
    } else {
        Actions::Continuous(continuous)
    }
}

fn check_buffers(spec: &crate::EnvSpec, out: &StepBuffers, t: usize) -> Result<(), String> {
    let at = |what: &str| format!("step {t}: {what}");
    if let Some(i) = out.obs.iter().position(|x| !x.is_finite()) {
        return Err(at(&format!("observation value {i} is not finite")));
    }
    if out.state.iter().any(|x| !x.is_finite()) {
        return Err(at("the state is not finite"));
    }
    if !out.reward.is_finite() {
        return Err(at("the reward is not finite"));
    }
    if out.violations.iter().any(|v| !v.is_finite() || *v < 0.0) {
        return Err(at("a violation is negative or not finite"));
    }
    if let Some(n_actions) = spec.n_actions()
        && let Some(a) = out
            .avail
            .chunks_exact(n_actions)
            .position(|row| row.iter().all(|&x| x == 0))
    {
        return Err(at(&format!("agent {a} has no available action")));
    }
    for (a, &dim) in spec.obs_dims.iter().enumerate() {
        if out.obs_of(a)[dim..].iter().any(|&x| x != 0.0) {
            return Err(at(&format!(
                "agent {a}: padding past its observation size is not zero"
            )));
        }
    }
    Ok(())
}
