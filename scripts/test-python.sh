#!/usr/bin/env bash
# The Python package's tests (python/tests), as scripts/test.sh runs them: installs the
# package with `pip install ./python` into a virtual environment of its own (PyPI's maturin
# builds the extension) and runs pytest. Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."

target=${CARGO_TARGET_DIR:-$PWD/target}
venv=${SO2_MADT_PYTHON_VENV:-$target/python-venv}
python=${PYTHON:-python3}
if [[ ! -x "$venv/bin/python" ]]; then
    "$python" -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r python/requirements-test.txt
# The dev profile (optimised, see Cargo.toml) that the Rust tests built: the workspace's
# crates are compiled already. A user's `pip install ./python` builds the release profile.
# With multi-agent MuJoCo unless the MuJoCo tests are skipped too (scripts/test.sh).
# With `mpi` as the Rust builds have it (scripts/test.sh), so that they share their crates.
args="--profile dev"
features=()
if [[ "${SO2_MADT_SKIP_MUJOCO:-0}" != 1 ]]; then
    features+=(mujoco)
fi
if [[ "${SO2_MADT_SKIP_MPI:-0}" != 1 ]]; then
    features+=(mpi)
fi
if ((${#features[@]} > 0)); then
    args+=" --features $(IFS=,; echo "${features[*]}")"
fi
PATH="$venv/bin:$PATH" MATURIN_PEP517_ARGS="$args" "$venv/bin/pip" install --quiet \
    --disable-pip-version-check --no-build-isolation --force-reinstall --no-deps ./python
# The dataset tests record data with the CLI: the debug build `cargo test` made (or one
# made here when this runs alone).
bin="$target/debug/so2-madt"
[[ -x "$bin" ]] || cargo build --locked --bin so2-madt
SO2_MADT_BIN="$bin" "$venv/bin/python" -m pytest python/tests -q "$@"
