#!/usr/bin/env bash
# rMAPPO (`so2-madt bench train --algo rmappo`) and JaxMARL's MAPPO on SMAX 2s3z alternated in
# the same minutes, at the online-engine issue's two shapes, ROUNDS times; one line per run.
#   JAXMARL_MAPPO=<JaxMARL checkout>/baselines/MAPPO PYTHON=<venv>/bin/python \
#       scripts/rmappo_vs_jaxmarl.sh [ROUNDS]
# (the venv: see scripts/bench_jaxmarl_mappo.py). Build first: cargo build --release.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin="$root/target/release/so2-madt"
peer="${PYTHON:-python3} $root/scripts/bench_jaxmarl_mappo.py"
: "${JAXMARL_MAPPO:?set JAXMARL_MAPPO to the baselines/MAPPO folder of a JaxMARL checkout}"
ours() { "$bin" bench train --algo rmappo --env smac:2s3z --json "$@" 2>/dev/null | tail -1; }
theirs() { (cd "$JAXMARL_MAPPO" && $peer "$@" 2>/dev/null | tail -1); }
big=(--set envs=128 --set rollout_steps=128 --set ppo.epochs=4 --set ppo.minibatches=4)
for round in $(seq "${1:-3}"); do
    echo "round $round peak: $("$bin" bench peak --json)"
    echo "round $round 8x200 ours chunk 10: $(ours --steps 16000)"
    echo "round $round 8x200 ours chunk 200: $(ours --steps 16000 --set recurrent.chunk_length=200)"
    echo "round $round 8x200 jaxmarl: $(theirs 8 200 10 1 10)"
    echo "round $round 128x128 ours chunk 16: $(ours --steps 65536 "${big[@]}" --set recurrent.chunk_length=16)"
    echo "round $round 128x128 ours chunk 128: $(ours --steps 65536 "${big[@]}" --set recurrent.chunk_length=128)"
    echo "round $round 128x128 jaxmarl: $(theirs 128 128 4 4 4)"
done
