"""The SMAC-compatible simulator with SMAC's own Python interfaces.

- :class:`SMACEnv`: the method set of SMAC v1's ``StarCraft2Env`` (``reset``,
  ``step(actions) -> (reward, terminated, info)``, ``get_obs``, ``get_state``,
  ``get_avail_actions``, ``get_env_info``, ...), so pymarl- and epymarl-style code runs
  unchanged: replace ``StarCraft2Env(map_name=...)`` by ``SMACEnv(map_name=...)``.
- :func:`parallel_env`: the same maps as a PettingZoo ``ParallelEnv``.

>>> env = SMACEnv(map_name="3m", seed=0)
>>> obs, state = env.reset()
>>> reward, terminated, info = env.step([1] * env.n_agents)

It is not StarCraft II: its interface, unit stats, observations and rewards are SMAC's, its
dynamics are its own (docs/smac-fidelity.md). Every step's ``info`` also carries ``costs``,
the safety violations by kind (``unit_lost``, ``resource_waste``, ``dangerous_area``,
``exposed_low_health``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._core import Env, env_ids
from .parallel import fresh_seed
from .parallel import parallel_env as _parallel_env

__all__ = ["MAPS", "SMACEnv", "parallel_env"]

# SMAC's StarCraft2Env options at their defaults, which is what the simulator implements.
_SIMULATED = {
    "step_mul": 8,
    "move_amount": 2,
    "difficulty": "7",
    "obs_all_health": True,
    "obs_own_health": True,
    "obs_last_action": False,
    "obs_pathing_grid": False,
    "obs_terrain_height": False,
    "obs_instead_of_state": False,
    "obs_timestep_number": False,
    "state_last_action": True,
    "state_timestep_number": False,
    "reward_sparse": False,
    "reward_only_positive": True,
    "reward_death_value": 10,
    "reward_win": 200,
    "reward_defeat": 0,
    "reward_negative_scale": 0.5,
    "reward_scale": True,
    "reward_scale_rate": 20,
    "heuristic_ai": False,
    "heuristic_rest": False,
}
# Options about StarCraft II itself (its binary, replays, window, logging): no simulation
# here depends on them, so any value is accepted.
_IGNORED = {
    "game_version",
    "replay_dir",
    "replay_prefix",
    "window_size_x",
    "window_size_y",
    "debug",
}

#: The SMAC maps the simulator has.
MAPS = [i.removeprefix("smac:") for i in env_ids() if i.startswith("smac:")]


def parallel_env(
    map_name: str = "8m",
    seed: int | None = None,
    render_mode: str | None = None,
    invalid_action: str = "stop",
):
    """SMAC map ``map_name`` as a PettingZoo ``ParallelEnv`` (see :mod:`so2_madt.parallel`)."""
    return _parallel_env(
        f"smac:{map_name}", seed=seed, render_mode=render_mode, invalid_action=invalid_action
    )


class SMACEnv:
    """SMAC v1's ``StarCraft2Env`` interface on map ``map_name``.

    ``seed`` numbers the episodes: the ``k``-th ``reset`` starts episode
    ``derive_seed(seed, 0, k)``, as ``so2-madt collect --envs 1 --seed seed`` does; ``None``
    draws a seed from the OS (``seed()`` tells it). SMAC's options are accepted at the
    values the simulator implements (its defaults) and refused otherwise;
    ``continuing_episode`` is SMAC's: with it, ``info["episode_limit"]`` marks an episode
    cut off by the step limit.
    """

    def __init__(
        self,
        map_name: str = "8m",
        seed: int | None = None,
        continuing_episode: bool = False,
        **options: Any,
    ):
        for name, value in options.items():
            if name in _IGNORED:
                continue
            if name not in _SIMULATED:
                raise TypeError(f"SMACEnv() got an unexpected keyword argument {name!r}")
            if value != _SIMULATED[name]:
                raise ValueError(
                    f"{name}={value!r}: the simulator implements SMAC's default "
                    f"{name}={_SIMULATED[name]!r} only"
                )
        self.map_name = map_name
        self._seed = fresh_seed() if seed is None else int(seed)
        self._env = Env(f"smac:{map_name}", seed=self._seed)
        spec = self._env.spec
        self.n_agents = spec["n_agents"]
        self.n_actions = spec["action_spaces"][0]["n"]
        self.n_enemies = self.n_actions - 6
        self.episode_limit = spec["episode_limit"]
        self.continuing_episode = continuing_episode
        self.safety_kinds = list(spec["safety_kinds"])
        self._obs_size = spec["obs_dim"]
        self._state_size = spec["state_dim"]
        self.battles_won = 0
        self.battles_game = 0
        self.timeouts = 0
        self.restarts = 0

    # -- episodes
    def reset(self):
        """Starts the next episode; returns ``(obs, state)`` as SMAC does."""
        self._env.reset()
        return self.get_obs(), self.get_state()

    def step(self, actions):
        """Applies one action per agent (a list, an array, a tensor on any device); returns
        ``(reward, terminated, info)``. ``terminated`` is true at a win, a loss or the step
        limit, as in SMAC."""
        reward, terminated, truncated = self._env.step(actions)
        info = self._env.info()
        costs = self._env.violations().tolist()
        out = {
            "battle_won": info["battle_won"],
            "dead_allies": info["dead_allies"],
            "dead_enemies": info["dead_enemies"],
            "costs": dict(zip(self.safety_kinds, costs)),
        }
        if terminated or truncated:
            self.battles_game += 1
            if info["battle_won"]:
                self.battles_won += 1
            elif truncated:
                self.timeouts += 1
            if truncated and self.continuing_episode:
                out["episode_limit"] = True
        return float(reward), bool(terminated or truncated), out

    # -- observations
    def get_obs(self) -> list[np.ndarray]:
        """Every agent's observation, a list of ``[obs_size]`` arrays."""
        return list(self._env.obs())

    def get_obs_agent(self, agent_id: int) -> np.ndarray:
        return self._env.obs_agent(agent_id)

    def get_obs_size(self) -> int:
        return self._obs_size

    def get_state(self) -> np.ndarray:
        return self._env.state()

    def get_state_size(self) -> int:
        return self._state_size

    def get_avail_actions(self) -> list[list[int]]:
        return self._env.avail().tolist()

    def get_avail_agent_actions(self, agent_id: int) -> list[int]:
        if not 0 <= agent_id < self.n_agents:
            raise IndexError(f"agent {agent_id} of {self.n_agents}")
        return self._env.avail()[agent_id].tolist()

    def get_total_actions(self) -> int:
        return self.n_actions

    def get_env_info(self) -> dict[str, int]:
        return {
            "state_shape": self._state_size,
            "obs_shape": self._obs_size,
            "n_actions": self.n_actions,
            "n_agents": self.n_agents,
            "episode_limit": self.episode_limit,
        }

    def get_stats(self) -> dict[str, float]:
        # As SMAC v1's: the episodes cut off by the limit are its draws.
        return {
            "battles_won": self.battles_won,
            "battles_game": self.battles_game,
            "battles_draw": self.timeouts,
            "win_rate": self.battles_won / self.battles_game if self.battles_game else 0.0,
            "timeouts": self.timeouts,
            "restarts": self.restarts,
        }

    # -- the rest of SMAC's method set
    def seed(self) -> int:
        return self._seed

    def render(self, mode: str = "human"):
        raise NotImplementedError("the SMAC-compatible simulator has no renderer")

    def save_replay(self):
        raise NotImplementedError("the SMAC-compatible simulator writes no StarCraft II replays")

    def close(self):
        pass
