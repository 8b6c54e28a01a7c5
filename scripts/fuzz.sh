#!/usr/bin/env bash
# Fuzzes what so2-madt reads from disk or from a user (checkpoints, datasets, configs) with
# cargo fuzz, each target for a bounded time, from seeds made by a real run:
#   scripts/fuzz.sh [SECONDS per target, default 30] [TARGET ...]   (targets: fuzz/fuzz_targets)
# A crash fails the script, its input left in fuzz/artifacts/TARGET; fixed, the input goes to
# fuzz/regressions/TARGET, which tests/fuzz_regressions.rs replays in every test run.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-30}
shift || true
targets=("$@")
[[ ${#targets[@]} -gt 0 ]] || targets=(checkpoint dataset config)

# cargo fuzz passes -Z flags: the machine's nightly compiler, else stable told to accept them.
toolchain=()
if rustup run nightly rustc --version >/dev/null 2>&1; then
    toolchain=(+nightly)
else
    export RUSTC_BOOTSTRAP=1
fi
# Unoptimised: it only drives cargo and libFuzzer, and builds in half the time (24 s against
# 49 s on two cores).
command -v cargo-fuzz >/dev/null || cargo install --debug cargo-fuzz --version 0.13.2 --locked

# Seeds: a real dataset and checkpoint, packed as the targets unpack them, and the configs.
# The test run's binary (`cargo build --bin` alone would resolve features anew and rebuild
# candle: minutes on two cores).
bin=${CARGO_TARGET_DIR:-target}/debug/so2-madt
[[ -x $bin ]] || cargo build --locked --bin so2-madt
seeds=$(mktemp -d)
trap 'rm -rf "$seeds"' EXIT
"$bin" collect --env smac:3m --policy heuristic --quality mixed --episodes 6 --seed 1 \
    --shard-mib 1 --out "$seeds/data" >/dev/null
cat >"$seeds/pretrain.toml" <<TOML
dataset = "$seeds/data"
out = "$seeds/pre"
[budget]
unit_lost = 2.0
resource_waste = 1.0
dangerous_area = 10.0
exposed_low_health = 4.0
[model]
d_model = 8
n_layers = 1
n_heads = 1
context_len = 2
max_timestep = 64
[train]
epochs = 1
batch_size = 8
max_steps_per_epoch = 2
[eval]
episodes = 0
TOML
"$bin" pretrain --config "$seeds/pretrain.toml" >/dev/null
python3 - "$seeds" <<'PY'
import os, struct, sys
seeds = sys.argv[1]
def pack(directory, names, out):
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "wb") as f:
        for i, name in enumerate(names):
            path = os.path.join(directory, name)
            if os.path.exists(path):
                data = open(path, "rb").read()
                f.write(bytes([i]) + struct.pack("<I", len(data)) + data)
# The names and their order: fuzz/src/lib.rs, CHECKPOINT_FILES and DATASET_FILES.
pack(f"{seeds}/pre/checkpoint", ["manifest.json", "config.json", "model.safetensors",
     "conditioning.json", "trainer.json"], f"{seeds}/checkpoint/real")
pack(f"{seeds}/data", ["manifest.json", "episodes-00000.safetensors",
     "episodes-00001.safetensors"], f"{seeds}/dataset/real")
PY
mkdir -p "$seeds/config"
cp configs/*.toml "$seeds/config/"

for target in "${targets[@]}"; do
    [[ -d fuzz/regressions/$target ]] || { echo "fuzz.sh: no target $target" >&2; exit 2; }
    mkdir -p "fuzz/corpus/$target" "$seeds/$target" "fuzz/artifacts/$target"
    echo "fuzz.sh: $target for $seconds s" >&2
    log="$seeds/$target.log"
    before=$(ls "fuzz/artifacts/$target" | wc -l)
    if ! (cd fuzz && cargo ${toolchain[@]+"${toolchain[@]}"} fuzz run --dev --sanitizer none \
        "$target" "corpus/$target" "$seeds/$target" "regressions/$target" -- \
        -max_total_time="$seconds" -rss_limit_mb=4096 -timeout=20 -print_final_stats=1) \
        >"$log" 2>&1; then
        tail -n 60 "$log" >&2
        if [[ $(ls "fuzz/artifacts/$target" | wc -l) -gt $before ]]; then
            echo "fuzz.sh: $target found a crash; its input is in fuzz/artifacts/$target" >&2
        else
            echo "fuzz.sh: $target did not run (see above)" >&2
        fi
        exit 1
    fi
    grep -E '^stat::(number_of_executed_units|new_units_added|peak_rss_mb)|Done [0-9]+ runs' "$log" >&2 || true
done
