"""SO2-MADT from Python: the SMAC-compatible simulator (and multi-agent MuJoCo in a build with
the ``mujoco`` feature), a threaded vectorised env and the offline datasets.

- :mod:`so2_madt.smac`: ``SMACEnv`` (SMAC v1's ``StarCraft2Env`` method set) and
  ``parallel_env`` (a PettingZoo ``ParallelEnv``).
- :class:`VecEnv`: ``num_envs`` environments stepped on Rust threads, NumPy in and out.
- :mod:`so2_madt.datasets`: ``load(path)``, a dataset as NumPy arrays under D4RL's key names.
- :class:`Policy`: a pre-trained or fine-tuned checkpoint acting (``Policy.load(dir)``).
- :class:`Env`: one environment of any id :func:`env_ids` lists, the layer the others use.

The simulator is SMAC-compatible, not StarCraft II: its interface is SMAC's, its dynamics
are its own (the project's docs/smac-fidelity.md says how they differ).
"""

from . import datasets, mamujoco, smac
from ._core import (
    CheckpointError,
    DatasetError,
    Env,
    EnvError,
    Policy,
    VecEnv,
    __version__,
    derive_seed,
    env_ids,
)
from .parallel import parallel_env

__all__ = [
    "CheckpointError",
    "DatasetError",
    "Env",
    "EnvError",
    "Policy",
    "VecEnv",
    "__version__",
    "datasets",
    "derive_seed",
    "env_ids",
    "mamujoco",
    "parallel_env",
    "smac",
]
