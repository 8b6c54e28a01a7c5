#!/usr/bin/env bash
# The project's test command (the README's second set-up command, and what .ci/run runs).
# Installs what the tests need, then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."

# Two cores: keep candle's thread pool and the test harness from oversubscribing them.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}"
export PROPTEST_CASES="${PROPTEST_CASES:-256}"

# Real MuJoCo for the `mujoco` feature, from PyPI (idempotent).
./scripts/setup-mujoco.sh

cargo test --workspace --locked "$@"
# Multi-agent MuJoCo: madt-envs (parity with Gymnasium-Robotics, checker, VecEnv) and the
# CLI's env commands, with the feature on.
cargo test --locked -p madt-envs --features mujoco "$@"
cargo test --locked -p so2-madt --features mujoco --test cli_env "$@"
