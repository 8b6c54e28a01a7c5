"""Multi-agent MuJoCo through the bindings (an extension built with the `mujoco` feature,
as scripts/test-python.sh builds it)."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import so2_madt
from so2_madt.mamujoco import TASKS

pytestmark = pytest.mark.skipif(
    not TASKS, reason="the extension was built without the `mujoco` feature"
)


@pytest.mark.parametrize("scenario,conf", TASKS)
def test_parallel_api_and_seed(scenario, conf):
    parallel_api_test(so2_madt.mamujoco.parallel_env(scenario, conf, seed=0), num_cycles=200)
    parallel_seed_test(lambda: so2_madt.mamujoco.parallel_env(scenario, conf), num_cycles=100)


def test_every_task_and_the_global_variant():
    assert len(TASKS) == 10 and ("HalfCheetah", "2x3") in TASKS
    local = so2_madt.mamujoco.parallel_env("Ant", "4x2", seed=1)
    state = so2_madt.mamujoco.parallel_env("Ant", "4x2", global_observations=True, seed=1)
    obs, infos = local.reset(seed=3)
    gobs, _ = state.reset(seed=3)
    for agent in local.agents:
        assert np.array_equal(gobs[agent], state.state())
        assert "action_mask" not in infos[agent] and set(infos[agent]["costs"]) == set(
            local.env_spec["safety_kinds"]
        )
    with pytest.raises(ValueError, match="agent_obsk"):
        so2_madt.mamujoco.parallel_env("Ant", "4x2", agent_obsk=2)


def test_a_continuous_batch_is_its_environments_one_by_one():
    e, seed = 2, 4
    batch = so2_madt.VecEnv("mamujoco:HalfCheetah-2x3", e, seed=seed)
    singles = [so2_madt.Env("mamujoco:HalfCheetah-2x3") for _ in range(e)]
    for i, env in enumerate(singles):
        env.reset(episode_seed=so2_madt.derive_seed(seed, i, 0))
    obs, _ = batch.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        actions = rng.uniform(-1, 1, (e, 6)).astype(np.float32)
        obs, rewards, _, _, infos = batch.step(actions)
        for i, env in enumerate(singles):
            reward, _, _ = env.step(actions[i])
            assert rewards[i] == np.float32(reward)
            assert np.array_equal(obs[i], env.obs())
            assert np.array_equal(infos["costs"][i], env.violations())
