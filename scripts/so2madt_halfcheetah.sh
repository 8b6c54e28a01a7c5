#!/usr/bin/env bash
# SO2-MADT on mamujoco:HalfCheetah-2x3, as docs/results.md ("SO2-MADT on HalfCheetah-2x3")
# measures it: the MAPPO behaviour policy and its medium data (once), then per seed a
# pre-training, its held-out evaluations at budgets 5, 25 and 1000, a fine-tuning and its
# held-out evaluation; then the table (scripts/so2madt_halfcheetah_table.py).
#   scripts/so2madt_halfcheetah.sh OUT_DIR SEED...     # e.g. runs/so2madt-hc 11 12 13 14 15
# Needs a release build with `--features mujoco` (so2-madt on PATH, or SO2_MADT=path).
set -euo pipefail
configs="$(cd "$(dirname "$0")/.." && pwd)/configs"
bin=${SO2_MADT:-so2-madt}
out=$1; shift
mkdir -p "$out" && cd "$out"
if [[ ! -d runs/mappo-halfcheetah ]]; then
    "$bin" train --algo mappo --env mamujoco:HalfCheetah-2x3 --set seed=1 \
        --set 'out="runs/mappo-halfcheetah"' --json > mappo.json
fi
if [[ ! -d data/halfcheetah-medium ]]; then
    "$bin" collect --env mamujoco:HalfCheetah-2x3 --policy mappo:runs/mappo-halfcheetah/checkpoint \
        --quality medium --episodes 100 --seed 12 --envs 8 --out data/halfcheetah-medium
fi
for s in "$@"; do
    "$bin" pretrain --config "$configs/pretrain-halfcheetah.toml" --set "train.seed=$s" \
        --set "out=\"runs/pre-$s\"" --json > "pre-$s.json"
    for budget in 5 25 1000; do
        "$bin" evaluate --checkpoint "runs/pre-$s/checkpoint" --episodes 50 --seed 2000000 \
            --budget "velocity=$budget" --json > "eval-pre-$s-$budget.json"
    done
    "$bin" finetune --config "$configs/finetune-halfcheetah.toml" --set "seed=$s" \
        --set "checkpoint=\"runs/pre-$s/checkpoint\"" --set "out=\"runs/ft-$s\"" --json > "ft-$s.json"
    "$bin" evaluate --checkpoint "runs/ft-$s/checkpoint" --episodes 50 --seed 2000000 \
        --json > "eval-ft-$s.json"
done
python3 "$(dirname "$configs")/scripts/so2madt_halfcheetah_table.py" . "$@"
