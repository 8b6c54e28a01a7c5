"""SMACEnv against SMAC v1's interface: the loop of SMAC's README runs unchanged."""

import numpy as np
import pytest

import so2_madt
from so2_madt.smac import MAPS, SMACEnv


def smac_readme_loop(env, n_episodes, rng):
    # SMAC's README example (smac/examples/random_agents.py), np.random replaced by a seeded
    # generator.
    env_info = env.get_env_info()
    n_actions = env_info["n_actions"]  # noqa: F841  (the README's line)
    n_agents = env_info["n_agents"]
    returns, wins = [], 0
    for _ in range(n_episodes):
        env.reset()
        terminated = False
        episode_reward = 0
        while not terminated:
            obs = env.get_obs()
            state = env.get_state()
            assert len(obs) == n_agents and obs[0].shape == (env_info["obs_shape"],)
            assert state.shape == (env_info["state_shape"],)
            actions = []
            for agent_id in range(n_agents):
                avail_actions = env.get_avail_agent_actions(agent_id)
                avail_actions_ind = np.nonzero(avail_actions)[0]
                action = rng.choice(avail_actions_ind)
                actions.append(action)
            reward, terminated, info = env.step(actions)
            episode_reward += reward
        returns.append(episode_reward)
        wins += info["battle_won"]
    env.close()
    return returns, wins


@pytest.mark.parametrize("map_name", MAPS)
def test_the_readme_random_agents_run_on_every_map(map_name):
    env = SMACEnv(map_name=map_name, seed=3)
    returns, _ = smac_readme_loop(env, 2, np.random.default_rng(0))
    stats = env.get_stats()
    assert stats["battles_game"] == 2
    assert all(np.isfinite(returns)) and all(r >= 0 for r in returns)
    assert env.get_total_actions() == env.n_enemies + 6


def test_same_seed_same_episodes_and_the_info_of_an_ending():
    a = smac_readme_loop(SMACEnv("3m", seed=11), 3, np.random.default_rng(5))
    b = smac_readme_loop(SMACEnv("3m", seed=11), 3, np.random.default_rng(5))
    c = smac_readme_loop(SMACEnv("3m", seed=12), 3, np.random.default_rng(5))
    assert a == b
    assert a != c


def test_env_info_and_the_episode_limit_flag():
    assert SMACEnv("3m", seed=0).get_env_info() == {
        "state_shape": 48,
        "obs_shape": 30,
        "n_actions": 9,
        "n_agents": 3,
        "episode_limit": 60,
    }
    rng = np.random.default_rng(1)
    for continuing in (True, False):
        env = SMACEnv("8m", seed=2, continuing_episode=continuing)
        cut_off = 0
        for _ in range(30):
            env.reset()
            steps, terminated = 0, False
            while not terminated:
                masks = np.array(env.get_avail_actions())
                actions = (rng.random(masks.shape) * masks).argmax(1)
                _, terminated, info = env.step(actions)
                steps += 1
                assert set(info["costs"]) == set(env.safety_kinds)
            limit = steps == env.episode_limit and not info["battle_won"]
            assert info.get("episode_limit", False) == (continuing and limit)
            cut_off += limit
        # Random play on 8m runs into the limit in about one episode in five.
        assert cut_off > 0
        stats = env.get_stats()
        assert stats["timeouts"] == cut_off
        assert stats["battles_draw"] == cut_off  # as SMAC v1 counts draws
        assert stats["battles_game"] == 30


def test_options_the_simulator_does_not_implement_are_refused():
    SMACEnv("3m", seed=0, difficulty="7", game_version="4.10", replay_dir="x")
    with pytest.raises(ValueError, match="obs_last_action"):
        SMACEnv("3m", obs_last_action=True)
    with pytest.raises(TypeError, match="colour"):
        SMACEnv("3m", colour="red")
    with pytest.raises(so2_madt.EnvError, match="smac:4m"):
        SMACEnv("4m")


def test_bad_actions_raise_and_leave_the_episode_playable():
    env = SMACEnv("3m", seed=0)
    with pytest.raises(so2_madt.EnvError, match="reset"):
        env.step([1, 1, 1])
    env.reset()
    with pytest.raises(so2_madt.EnvError, match="masked out"):
        env.step([0, 1, 1])  # no-op is for the dead
    with pytest.raises(so2_madt.EnvError, match="only 9 actions"):
        env.step([1, 1, 9])
    with pytest.raises(ValueError, match="-1 is not an action index"):
        env.step([1, 1, -1])
    with pytest.raises(so2_madt.EnvError):
        env.step([1, 1])
    with pytest.raises(TypeError):
        env.step([1.0, 1.0, 1.0])
    _, terminated, _ = env.step(np.array([1, 1, 1], dtype=np.int64))
    assert not terminated

    class CudaTensor:
        # What pymarl passes: NumPy cannot read it; detached and on the CPU it can be.
        def __array__(self, *args, **kwargs):
            raise TypeError("can't convert cuda:0 device type tensor to numpy")

        def detach(self):
            return self

        def cpu(self):
            return np.array([1, 1, 1])

    _, terminated, _ = env.step(CudaTensor())
    assert not terminated
    with pytest.raises(TypeError, match="one per agent"):
        env.step(1)


def test_core_env_refuses_two_seeds_and_agents_out_of_range():
    env = so2_madt.Env("smac:3m", seed=0)
    with pytest.raises(ValueError, match="not both"):
        env.reset(seed=1, episode_seed=2)
    env.reset()
    with pytest.raises(IndexError, match="agent 3 of 3"):
        env.obs_agent(3)
    with pytest.raises(IndexError, match="agent 3 of 3"):
        SMACEnv("3m", seed=0).get_avail_agent_actions(3)
