"""Multi-agent MuJoCo (Gymnasium-Robotics' MaMuJoCo v1 tasks on real MuJoCo) as PettingZoo
``ParallelEnv``\\ s, named as Gymnasium-Robotics names them.

>>> env = so2_madt.mamujoco.parallel_env("HalfCheetah", "2x3", seed=0)   # doctest: +SKIP

Needs an extension built with the ``mujoco`` feature, after ``scripts/setup-mujoco.sh``:
``MATURIN_PEP517_ARGS="--features mujoco" pip install ./python``; :data:`TASKS` is empty
otherwise. Agents observe their own joints and their neighbours' (``agent_obsk=1``);
``global_observations=True`` gives every agent the state instead, as the MaMuJoCo code of
MAPPO, HARL and MACPO does. ``infos[agent]["costs"]`` holds the velocity cost.
"""

from __future__ import annotations

from ._core import env_ids
from .parallel import parallel_env as _parallel_env

__all__ = ["TASKS", "parallel_env"]

#: ``(scenario, agent_conf)`` of every task this build has.
TASKS = [
    tuple(i.removeprefix("mamujoco:").split("-", 1)) for i in env_ids() if i.startswith("mamujoco:")
]


def parallel_env(
    scenario: str,
    agent_conf: str,
    agent_obsk: int = 1,
    global_observations: bool = False,
    seed: int | None = None,
    render_mode: str | None = None,
):
    """Task ``scenario``-``agent_conf`` (e.g. ``"Ant", "4x2"``) as a ``ParallelEnv``."""
    if agent_obsk != 1:
        raise ValueError(f"agent_obsk={agent_obsk}: the tasks implement agent_obsk=1")
    env_id = f"mamujoco:{scenario}-{agent_conf}" + (":global" if global_observations else "")
    return _parallel_env(env_id, seed=seed, render_mode=render_mode)
