#!/usr/bin/env bash
# The project's test command (the README's second set-up command, and what .ci/run runs).
# Installs what the tests need, then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."

# Two cores: keep candle's thread pool and the test harness from oversubscribing them.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}"
export PROPTEST_CASES="${PROPTEST_CASES:-256}"

# Real MuJoCo for the `mujoco` feature, from PyPI (idempotent). SO2_MADT_SKIP_MUJOCO=1 runs
# everything else on a machine without PyPI.
if [[ "${SO2_MADT_SKIP_MUJOCO:-0}" != 1 ]]; then
    ./scripts/setup-mujoco.sh
fi

cargo test --workspace --locked "$@"
if [[ "${SO2_MADT_SKIP_MUJOCO:-0}" == 1 ]]; then
    echo "test.sh: SO2_MADT_SKIP_MUJOCO=1: the multi-agent MuJoCo tests were skipped" >&2
    exit 0
fi
# Multi-agent MuJoCo with the feature on: madt-envs' MuJoCo tests (parity with
# Gymnasium-Robotics, checker, VecEnv, no allocation) and the CLI's env commands. One
# workspace-wide invocation, so the rebuild the feature causes happens once.
cargo test --workspace --locked --features so2-madt/mujoco \
    --test mamujoco --test mamujoco_parity --test mamujoco_missing_assets --test no_alloc \
    --test cli_env "$@"
