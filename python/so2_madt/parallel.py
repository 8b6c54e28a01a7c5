"""A PettingZoo ``ParallelEnv`` over any environment of the toolkit.

>>> env = so2_madt.parallel_env("smac:3m", seed=0)
>>> obs, infos = env.reset(seed=1)
>>> actions = {a: env.action_space(a).sample(infos[a]["action_mask"]) for a in env.agents}
>>> obs, rewards, terminations, truncations, infos = env.step(actions)

Agents are ``agent_0 .. agent_{n-1}`` in the environment's agent order. Rewards are the team
reward, given to every agent. ``infos[agent]`` holds ``action_mask`` (``int8``, as
Gymnasium's masked ``Discrete.sample`` takes it) for discrete actions and ``costs``, the step's
safety violations by kind (team costs: every agent gets the same). On SMAC maps an agent whose
unit dies is terminated at that step and leaves ``agents`` (SMAC gives a dead unit no action
but no-op); the others play on.

An action the mask forbids (PettingZoo's seed test samples without masks) is played as
SMAC's ``stop`` (action 1, which a live unit always has) and flagged in
``infos[agent]["invalid_action"]``; ``invalid_action="raise"`` makes it an error instead.
Action indices out of range are always an error.
"""

from __future__ import annotations

import functools
import operator
import os
from typing import Any

import numpy as np

from ._core import Env

__all__ = ["fresh_seed", "parallel_env"]


def fresh_seed() -> int:
    """A seed from the OS, as SMAC and Gymnasium draw one when none is given."""
    return int.from_bytes(os.urandom(8), "little") >> 1


def parallel_env(
    env_id: str,
    seed: int | None = None,
    render_mode: str | None = None,
    invalid_action: str = "stop",
):
    """The environment ``env_id`` (see :func:`so2_madt.env_ids`) as a PettingZoo
    ``ParallelEnv``; needs ``pip install so2-madt[pettingzoo]``."""
    return _parallel_class()(
        env_id, seed=seed, render_mode=render_mode, invalid_action=invalid_action
    )


@functools.cache
def _parallel_class():
    # PettingZoo and Gymnasium are optional: imported when a ParallelEnv is asked for.
    import gymnasium
    from pettingzoo import ParallelEnv as PettingZooParallelEnv

    class ParallelEnv(PettingZooParallelEnv):
        metadata = {"name": "so2_madt_v0", "render_modes": [], "is_parallelizable": True}

        def __init__(
            self,
            env_id: str,
            seed: int | None = None,
            render_mode: str | None = None,
            invalid_action: str = "stop",
        ):
            if render_mode is not None:
                raise ValueError(f"{env_id} has no renderer; render_mode must be None")
            if invalid_action not in ("stop", "raise"):
                raise ValueError(
                    f"invalid_action must be 'stop' or 'raise', not {invalid_action!r}"
                )
            self._invalid_action = invalid_action
            self.render_mode = None
            self._env = Env(env_id, seed=fresh_seed() if seed is None else seed)
            spec = self._env.spec
            self.env_spec = spec
            self._n = spec["n_agents"]
            self.possible_agents = [f"agent_{i}" for i in range(self._n)]
            self.agents: list[str] = []
            self._index = {a: i for i, a in enumerate(self.possible_agents)}
            # A dead SMAC unit's mask allows only no-op; a live one always has stop.
            self._smac = spec["id"].startswith("smac:")
            self._safety_kinds = list(spec["safety_kinds"])
            spaces = spec["action_spaces"]
            self._discrete = all(s["kind"] == "discrete" for s in spaces)
            # Where each agent's values start in a continuous joint action.
            dims = [1 if s["kind"] == "discrete" else s["dim"] for s in spaces]
            self._action_starts = np.cumsum([0] + dims)
            self._observation_spaces = {
                a: gymnasium.spaces.Box(-np.inf, np.inf, (d,), np.float32)
                for a, d in zip(self.possible_agents, spec["obs_dims"])
            }
            self._action_spaces = {
                a: (
                    gymnasium.spaces.Discrete(s["n"])
                    if s["kind"] == "discrete"
                    else gymnasium.spaces.Box(s["low"], s["high"], (s["dim"],), np.float32)
                )
                for a, s in zip(self.possible_agents, spaces)
            }
            self.observation_spaces = self._observation_spaces
            self.action_spaces = self._action_spaces
            self.state_space = gymnasium.spaces.Box(
                -np.inf, np.inf, (spec["state_dim"],), np.float32
            )

        def observation_space(self, agent: str):
            return self._observation_spaces[agent]

        def action_space(self, agent: str):
            return self._action_spaces[agent]

        def reset(self, seed: int | None = None, options: dict | None = None):
            self._env.reset(seed)
            self.agents = self.possible_agents[:]
            self._masks = self._env.avail() if self._discrete else None
            return self._observations(self.agents), self._infos(self.agents, None, set())

        def step(self, actions: dict[str, Any]):
            acting = self.agents
            unknown = set(actions) - set(acting)
            if unknown:
                raise ValueError(f"actions for agents that are not playing: {sorted(unknown)}")
            missing = [a for a in acting if a not in actions]
            if missing:
                raise ValueError(f"no action for {missing}")
            invalid = set()
            if self._discrete:
                joint = np.zeros(self._n, np.uint32)  # no-op for the dead
                n_actions = self._masks.shape[1]
                for a in acting:
                    # operator.index: NumPy's and Python's integers, not floats.
                    i, action = self._index[a], operator.index(actions[a])
                    if not 0 <= action < n_actions:
                        raise ValueError(f"{a}: action {action} is not in [0, {n_actions})")
                    if not self._masks[i, action]:
                        # Stop is SMAC's always-available action; elsewhere there is none.
                        if self._invalid_action == "raise" or not self._smac:
                            raise ValueError(f"{a}: action {action} is masked out at this step")
                        invalid.add(a)
                        action = 1
                    joint[i] = action
            else:
                starts = self._action_starts
                joint = np.zeros(starts[-1], np.float32)
                for a in acting:
                    i = self._index[a]
                    joint[starts[i] : starts[i + 1]] = actions[a]
            reward, terminated, truncated = self._env.step(joint)
            died = set()
            if self._discrete:
                self._masks = self._env.avail()
            if self._smac:
                died = {a for a in acting if self._masks[self._index[a], 1:].sum() == 0}
            terminations = {a: bool(terminated) or a in died for a in acting}
            truncations = {a: bool(truncated) and a not in died for a in acting}
            rewards = {a: float(reward) for a in acting}
            observations = self._observations(acting)
            infos = self._infos(acting, self._env.violations(), invalid)
            self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
            return observations, rewards, terminations, truncations, infos

        def state(self) -> np.ndarray:
            return self._env.state()

        def render(self):
            return None

        def close(self):
            pass

        def _observations(self, agents):
            obs = self._env.obs()
            dims = self.env_spec["obs_dims"]
            return {a: obs[self._index[a], : dims[self._index[a]]] for a in agents}

        def _infos(self, agents, violations, invalid):
            costs = dict(
                zip(
                    self._safety_kinds,
                    [0.0] * len(self._safety_kinds) if violations is None else violations.tolist(),
                )
            )
            infos = {}
            for a in agents:
                info = {"costs": dict(costs)}
                if self._discrete:
                    info["action_mask"] = self._masks[self._index[a]]
                    info["invalid_action"] = a in invalid
                infos[a] = info
            return infos

    return ParallelEnv


def __getattr__(name: str):
    # `so2_madt.parallel.ParallelEnv` without importing PettingZoo at package import.
    if name == "ParallelEnv":
        return _parallel_class()
    raise AttributeError(name)
