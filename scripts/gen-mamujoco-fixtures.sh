#!/usr/bin/env bash
# Regenerates madt-envs' multi-agent MuJoCo parity fixtures from the Python reference
# (Gymnasium-Robotics 1.4.2 on Gymnasium 1.4.0 and MuJoCo 3.17.0, from PyPI, in a venv under
# vendor/). The fixtures are committed; run this only to re-derive them.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=vendor/mamujoco-venv
if [[ ! -x "$venv/bin/python" ]]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet mujoco==3.17.0 gymnasium==1.4.0 gymnasium-robotics==1.4.2
fi
"$venv/bin/python" scripts/mamujoco_fixtures.py crates/madt-envs/tests/fixtures/mamujoco
