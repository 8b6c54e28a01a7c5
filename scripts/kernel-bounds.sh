#!/usr/bin/env bash
# How much of its f32 error bound each kernel check uses: the worst ratio of error to bound,
# per check and per tensor, over the cases of tests/kernels.rs (the figures of
# docs/architecture.md, "How the kernels are checked on every CPU").
# Usage: scripts/kernel-bounds.sh [CASES] [SEED]; MADT_SIMD picks the tier as usual.
set -euo pipefail
cd "$(dirname "$0")/.."
KERNEL_BOUND_REPORT=1 PROPTEST_CASES="${1:-2000}" PROPTEST_RNG_SEED="${2:-20261217}" \
    cargo test -p madt-model --locked --test kernels -- --nocapture --test-threads 1 2>&1 \
    | awk '$1 == "bound" { k = $2 " " $3; if (!(k in worst) || $4 + 0 > worst[k]) worst[k] = $4 + 0; n[k]++ }
           END { for (k in worst) printf "%-40s %-12s worst %.3g of the bound over %d cases\n", substr(k, 1, index(k, " ") - 1), substr(k, index(k, " ") + 1), worst[k], n[k] }' \
    | sort
