//! Multi-agent MuJoCo against the Python reference: fixtures recorded from Gymnasium-Robotics
//! 1.4.2 MaMuJoCo v1 on MuJoCo 3.17.0 (scripts/gen-mamujoco-fixtures.sh) replayed from the
//! same initial state under the same actions. Observations, state, reward, the speed behind
//! the velocity cost, the cost and termination must agree to 1e-5 relative.
#![cfg(feature = "mujoco")]

use madt_envs::mamujoco::{MaMujocoEnv, TASKS};
use madt_envs::{Actions, MultiAgentEnv, StepBuffers};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    id: String,
    obs_dims: Vec<usize>,
    action_dims: Vec<usize>,
    qpos0: Vec<f64>,
    qvel0: Vec<f64>,
    obs0: Vec<Vec<f64>>,
    state0: Vec<f64>,
    actions: Vec<Vec<f32>>,
    obs: Vec<Vec<Vec<f64>>>,
    state: Vec<Vec<f64>>,
    reward: Vec<f64>,
    speed: Vec<f64>,
    cost: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

fn close(got: f64, want: f64) -> bool {
    (got - want).abs() <= 1e-5 * want.abs() + 1e-7
}

fn compare(what: &str, got: &[f32], want: &[f64]) -> Result<(), String> {
    if got.len() != want.len() {
        return Err(format!(
            "{what}: {} values, reference has {}",
            got.len(),
            want.len()
        ));
    }
    match got
        .iter()
        .zip(want)
        .position(|(&g, &w)| !close(f64::from(g), w))
    {
        Some(i) => Err(format!("{what}[{i}] = {}, reference {}", got[i], want[i])),
        None => Ok(()),
    }
}

fn check_observations(
    env_obs: &StepBuffers,
    dims: &[usize],
    obs: &[Vec<f64>],
    state: &[f64],
    at: &str,
) -> Result<(), String> {
    for (agent, (want, &dim)) in obs.iter().zip(dims).enumerate() {
        let row = env_obs.obs_of(agent);
        compare(&format!("{at} obs of agent {agent}"), &row[..dim], want)?;
        if row[dim..].iter().any(|&v| v != 0.0) {
            return Err(format!("{at}: agent {agent}'s padding is not zero"));
        }
    }
    compare(&format!("{at} state"), &env_obs.state, state)
}

fn replay(fixture: &Fixture) -> Result<(), String> {
    let mut env = MaMujocoEnv::from_id(&fixture.id).map_err(|e| e.to_string())?;
    let spec = env.spec().clone();
    if spec.obs_dims != fixture.obs_dims || spec.action_dims() != fixture.action_dims {
        return Err(format!(
            "spec {:?} / {:?} differs from the reference",
            spec.obs_dims,
            spec.action_dims()
        ));
    }
    let mut out = StepBuffers::new(&spec);
    env.reset_to(&fixture.qpos0, &fixture.qvel0, &mut out)
        .map_err(|e| e.to_string())?;
    check_observations(
        &out,
        &fixture.obs_dims,
        &fixture.obs0,
        &fixture.state0,
        "reset",
    )?;
    for (t, actions) in fixture.actions.iter().enumerate() {
        env.step(Actions::Continuous(actions), &mut out)
            .map_err(|e| e.to_string())?;
        let at = format!("step {t}");
        check_observations(
            &out,
            &fixture.obs_dims,
            &fixture.obs[t],
            &fixture.state[t],
            &at,
        )?;
        compare(&format!("{at} reward"), &[out.reward], &[fixture.reward[t]])?;
        if !close(env.speed(), fixture.speed[t]) {
            return Err(format!(
                "{at}: speed {} vs reference {}",
                env.speed(),
                fixture.speed[t]
            ));
        }
        if f64::from(out.violations[0]) != fixture.cost[t]
            || out.terminated != fixture.terminated[t]
            || out.truncated != fixture.truncated[t]
        {
            return Err(format!(
                "{at}: cost/terminated/truncated {}/{}/{} vs reference {}/{}/{}",
                out.violations[0],
                out.terminated,
                out.truncated,
                fixture.cost[t],
                fixture.terminated[t],
                fixture.truncated[t]
            ));
        }
    }
    Ok(())
}

#[test]
fn every_task_matches_gymnasium_robotics() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mamujoco");
    let mut failures = Vec::new();
    for task in TASKS {
        let path = format!("{dir}/{}-{}.json", task.robot.name(), task.conf);
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
        let fixture: Fixture = serde_json::from_str(&text).unwrap();
        assert_eq!(fixture.id, task.id());
        assert!(
            fixture.actions.len() >= 10,
            "{}: a fixture of {} steps proves little",
            task.id(),
            fixture.actions.len()
        );
        if let Err(e) = replay(&fixture) {
            failures.push(format!("{}: {e}", task.id()));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
