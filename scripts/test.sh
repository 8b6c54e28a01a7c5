#!/usr/bin/env bash
# The project's test command (the README's second set-up command, and what .ci/run runs).
# Installs what the tests need, then runs every test of the workspace.
set -euo pipefail
cd "$(dirname "$0")/.."

# Two cores: keep candle's thread pool and the test harness from oversubscribing them.
export RAYON_NUM_THREADS="${RAYON_NUM_THREADS:-2}"
export PROPTEST_CASES="${PROPTEST_CASES:-256}"
# In CI the property tests draw the same cases every run (persisted regressions are replayed
# first either way), so that a red CI means a change broke something, not a new draw.
if [[ "${CI:-}" == true ]]; then
    export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-20261217}"
fi

# Real MuJoCo for the `mujoco` feature, from PyPI (idempotent). SO2_MADT_SKIP_MUJOCO=1 runs
# everything else on a machine without PyPI.
if [[ "${SO2_MADT_SKIP_MUJOCO:-0}" != 1 ]]; then
    ./scripts/setup-mujoco.sh
fi
# OpenMPI for the `mpi` feature, from Debian's packages (idempotent). SO2_MADT_SKIP_MPI=1 runs
# everything else on a machine without them. Every build below has the feature on: it brings
# bindgen, whose features on the build-time crates (syn, libc, memchr) would otherwise differ
# from one build to the next and rebuild the whole graph (candle included) each time.
mpi=()
if [[ "${SO2_MADT_SKIP_MPI:-0}" != 1 ]]; then
    ./scripts/setup-mpi.sh
    mpi=(--features so2-madt/mpi)
fi

# Every test target and the doc tests, not the examples: `cargo test` alone also builds them
# (about 40 s of CPU), and clippy's `--all-targets` in CI already checks them. Arguments that
# pick targets themselves (`--test end_to_end`) go to one plain `cargo test`.
picks=false
for arg in "$@"; do
    case $arg in
    --) break ;;
    --lib | --bins | --bin | --bin=* | --tests | --test | --test=* | --examples | --example | \
        --example=* | --benches | --bench | --bench=* | --doc | --all-targets) picks=true ;;
    esac
done
if $picks; then
    cargo test --workspace --locked "${mpi[@]}" "$@"
else
    # With `mpi`, tests/distributed.rs too: `mpirun -np 2` against one process.
    cargo test --workspace --locked --tests "${mpi[@]}" "$@"
    cargo test --workspace --locked --doc "${mpi[@]}" "$@"
fi

# The fused kernels on every instruction-set tier this CPU runs, not only the widest that
# the run above picked: a CPU without AVX-512 takes the AVX2 + FMA paths (ours and gemm's).
# Below AVX-512, gemm's AVX-512 kernels are built out too (madt-model without its default
# `avx512-gemm` feature), so that both halves run the narrower tier.
flags=$(grep -m1 '^flags' /proc/cpuinfo 2>/dev/null || true)
has() { [[ " $flags " == *" $1 "* ]]; }
tiers=(baseline)
if has avx2 && has fma; then tiers+=(avx2); fi
if has avx512f && has avx512vl && has avx512bw && has avx512dq; then tiers+=(avx512); fi
# The tier runs execute the test binaries the run above built: a cargo invocation that selects
# fewer targets resolves features anew (resolver 2 leaves the other packages' dev-dependencies
# out) and rebuilds candle and madt-model, minutes on two cores.
kernel_tests=$(cargo test --workspace --locked --tests --no-run --message-format=json "${mpi[@]}" "$@" 2>/dev/null |
    python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    t = m.get("target", {})
    if m.get("executable") and "test" in t.get("kind", []) and t.get("name") in ("kernels", "gru", "gru_net"):
        print(m["executable"])')
[[ $(wc -w <<<"$kernel_tests") == 3 ]] || { echo "test.sh: kernel test binaries not found" >&2; exit 1; }
for tier in "${tiers[@]}"; do
    echo "test.sh: [$SECONDS s] kernel checks on the $tier tier (${KERNEL_CASES:-2000} cases each)" >&2
    if [[ "$tier" != avx512 && " ${tiers[*]} " == *" avx512 "* ]]; then
        MADT_SIMD=$tier PROPTEST_CASES="${KERNEL_CASES:-2000}" cargo test -p madt-model \
            --no-default-features --locked --test kernels --test gru --test gru_net "$@"
        continue
    fi
    for exe in $kernel_tests; do
        # As cargo runs them: from the package root (proptest's regression files).
        (cd crates/madt-model && MADT_SIMD=$tier PROPTEST_CASES="${KERNEL_CASES:-2000}" \
            CARGO_MANIFEST_DIR="$PWD" "$exe")
    done
done
# The Python package (python/): built by PyPI's maturin into a virtual environment of its
# own, then its tests (PettingZoo's API and seed tests on every map, SMAC's v1 loop, VecEnv
# against its environments, datasets replayed bit for bit). SO2_MADT_SKIP_PYTHON=1 skips
# them on a machine without PyPI.
if [[ "${SO2_MADT_SKIP_PYTHON:-0}" != 1 ]]; then
    echo "test.sh: [$SECONDS s] the Python package" >&2
    ./scripts/test-python.sh
else
    echo "test.sh: SO2_MADT_SKIP_PYTHON=1: the Python package's tests were skipped" >&2
fi
if [[ "${SO2_MADT_SKIP_MPI:-0}" == 1 ]]; then
    echo "test.sh: SO2_MADT_SKIP_MPI=1: the data-parallel (MPI) tests were skipped" >&2
fi
if [[ "${SO2_MADT_SKIP_MUJOCO:-0}" == 1 ]]; then
    echo "test.sh: SO2_MADT_SKIP_MUJOCO=1: the multi-agent MuJoCo tests were skipped" >&2
    exit 0
fi
# Multi-agent MuJoCo with the feature on: madt-envs' MuJoCo tests (parity with
# Gymnasium-Robotics, checker, VecEnv, no allocation) and the CLI's env commands. One
# workspace-wide invocation, so the rebuild the feature causes happens once.
echo "test.sh: [$SECONDS s] the mujoco feature" >&2
cargo test --workspace --locked --features so2-madt/mujoco "${mpi[@]}" \
    --test mamujoco --test mamujoco_parity --test mamujoco_missing_assets --test no_alloc \
    --test cli_env "$@"
