"""Offline datasets (``so2-madt collect``'s directories) as NumPy arrays.

>>> data = so2_madt.datasets.load("runs/data-2s3z")           # doctest: +SKIP
>>> data["observations"].shape, data["costs"].shape          # doctest: +SKIP
((60211, 5, 80), (60211, 4))

Keys follow D4RL and DSRL (``observations``, ``actions``, ``rewards``, ``costs``,
``terminals``, ``timeouts``) with the multi-agent arrays beside them: ``states``,
``action_masks`` (discrete actions), ``episode_starts`` (``[E + 1]`` step offsets) and
``won`` (``[E]``). ``costs`` has one column per safety kind, in ``manifest(path)
["env_spec"]["safety_kinds"]`` order. A dataset that fails validation raises
:class:`so2_madt.DatasetError` naming the file.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from ._core import load_dataset, read_manifest

__all__ = ["load", "manifest"]


def load(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Every array of the dataset in directory ``path``, validated (checksums, shapes,
    dtypes, values) before any is returned."""
    return load_dataset(os.fspath(path))


def manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The dataset's ``manifest.json``: env id and spec, quality, behaviour policy, seed,
    measured return, win rate and costs, shards."""
    return json.loads(read_manifest(os.fspath(path)))
