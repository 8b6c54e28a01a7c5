"""The ParallelEnv passes PettingZoo's own API and seed tests."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import so2_madt
from so2_madt.smac import MAPS


@pytest.mark.parametrize("map_name", MAPS)
def test_parallel_api(map_name):
    parallel_api_test(so2_madt.smac.parallel_env(map_name, seed=0), num_cycles=1000)


@pytest.mark.parametrize("map_name", MAPS)
def test_parallel_seed(map_name):
    parallel_seed_test(lambda: so2_madt.smac.parallel_env(map_name))


def test_dead_agents_leave_and_the_team_reward_is_everyones():
    env = so2_madt.smac.parallel_env("3m", seed=0)
    left = set()
    for episode in range(5):
        obs, infos = env.reset(seed=episode)
        assert env.agents == env.possible_agents
        while env.agents:
            actions = {a: env.action_space(a).sample(infos[a]["action_mask"]) for a in env.agents}
            before = list(env.agents)
            obs, rewards, terms, truncs, infos = env.step(actions)
            assert set(rewards) == set(before) and len(set(rewards.values())) == 1
            gone = [a for a in before if terms[a] or truncs[a]]
            assert env.agents == [a for a in before if a not in gone]
            if env.agents and gone:
                left.update(gone)
                for a in gone:
                    assert np.all(obs[a] == 0)  # a dead unit sees nothing
            assert env.state().shape == env.state_space.shape
    assert left, "in five random episodes of 3m some unit dies before the end"
    with pytest.raises(ValueError, match="not playing"):
        env.reset(seed=0)
        env.step({"agent_7": 1})


def test_bad_settings_and_masked_actions_under_raise():
    with pytest.raises(ValueError, match="invalid_action"):
        so2_madt.smac.parallel_env("3m", invalid_action="ignore")
    with pytest.raises(ValueError, match="no renderer"):
        so2_madt.smac.parallel_env("3m", render_mode="human")
    env = so2_madt.smac.parallel_env("3m", seed=0, invalid_action="raise")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="masked out"):
        env.step({a: 0 for a in env.agents})  # no-op is for the dead
    with pytest.raises(ValueError, match="not in"):
        env.step({a: 9 for a in env.agents})
    with pytest.raises(TypeError):
        env.step({a: 1.5 for a in env.agents})
