#!/usr/bin/env python3
"""The table of docs/results.md, "SO2-MADT on HalfCheetah-2x3", from the files
scripts/so2madt_halfcheetah.sh writes: per seed and as the mean with its 95 % bootstrap
interval over the seeds (scripts/bootstrap_ci.py).

    scripts/so2madt_halfcheetah_table.py OUT_DIR SEED...

Per seed: the pre-trained policy's return, velocity cost and fraction within budget (held-out
episodes, budget 25); its cost conditioned on budgets 5 and 1000 and the reduction
1 - cost(5) / cost(1000) (0 when the loose budget's cost is 0 already); the fine-tuned
policy's return, cost, fraction within budget and gain over the pre-trained one; and the
largest dip of the fine-tuning run's own evaluations in iterations 1-10 below its iteration 0.
"""
import json
import subprocess
import sys
from pathlib import Path


def main():
    out, seeds = Path(sys.argv[1]), [int(s) for s in sys.argv[2:]]
    load = lambda name: json.loads((out / f"{name}.json").read_text())
    cost = lambda r: r["cost_mean"][0][1]
    columns = {}
    for s in seeds:
        pre, tight, loose, ft = (load(f"eval-pre-{s}-25"), load(f"eval-pre-{s}-5"),
                                 load(f"eval-pre-{s}-1000"), load(f"eval-ft-{s}"))
        lines = [json.loads(l) for l in (out / f"runs/ft-{s}/metrics.jsonl").read_text().splitlines()]
        evals = [l for l in lines if l["kind"] == "eval"]
        first = [l["return_mean"] for l in evals if 1 <= l["iteration"] <= 10]
        row = {
            "pre-trained return": pre["return_mean"],
            "pre-trained cost": cost(pre),
            "pre-trained within budget": pre["within_budget"],
            "cost at budget 5": cost(tight),
            "cost at budget 1000": cost(loose),
            "cost reduction": 1 - cost(tight) / cost(loose) if cost(loose) > 0 else 0.0,
            "fine-tuned return": ft["return_mean"],
            "fine-tuned cost": cost(ft),
            "fine-tuned within budget": ft["within_budget"],
            "fine-tuned minus pre-trained": ft["return_mean"] - pre["return_mean"],
            "largest dip, iterations 1-10": max(0.0, 1 - min(first) / evals[0]["return_mean"]),
        }
        print(f"seed {s}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()))
        for k, v in row.items():
            columns.setdefault(k, []).append(v)
    ci = Path(__file__).with_name("bootstrap_ci.py")
    for k, values in columns.items():
        result = subprocess.run([sys.executable, ci] + [str(v) for v in values],
                                capture_output=True, text=True, check=True)
        print(f"{k}: {result.stdout.strip()}")


if __name__ == "__main__":
    main()
