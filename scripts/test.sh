#!/usr/bin/env bash
# The project's test command (the README's second set-up command, and what .ci/run runs).
# Installs what the tests need, then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."

# Two cores: keep candle's thread pool and the test harness from oversubscribing them.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}"
export PROPTEST_CASES="${PROPTEST_CASES:-256}"

cargo test --workspace --locked "$@"
