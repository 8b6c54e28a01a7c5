#!/usr/bin/env python3
"""Mean and 95 % percentile-bootstrap interval over seeds, as docs/results.md reports them.

    scripts/bootstrap_ci.py 2830.3 1374.4 ...          # one value per seed
    scripts/bootstrap_ci.py --metric return_mean --kind eval --last RUN_DIR...

With run directories it reads each run's metrics.jsonl and takes the last line of `--kind`
(`eval` or `train`) for `--metric`; a list metric (`cost_mean`) takes `--index`. With
`--window N` it averages the metric over the lines of the last N env steps instead, weighted by
each line's episodes (train lines: the rollouts' finished episodes). 10,000 resamples of the
seeds with a fixed seed, so that the interval is reproducible.
"""
import argparse
import json
import random
import sys
from pathlib import Path


def last_value(run, kind, metric, index, window):
    path = Path(run) / "metrics.jsonl"
    if not path.is_file():
        sys.exit(f"{run}: not a run directory (no metrics.jsonl)")
    lines = [json.loads(l) for l in path.read_text().splitlines() if l]
    # A metric a line does not measure is null there (fine-tuning's KL without its anchor).
    lines = [l for l in lines if l.get("kind") == kind and l.get(metric) is not None]
    if not lines:
        sys.exit(f"{run}: no {kind} lines with {metric}")
    value = lambda l: float(l[metric][index] if isinstance(l[metric], list) else l[metric])
    if window is None:
        return value(lines[-1])
    end = lines[-1]["env_steps"]
    recent = [l for l in lines if l["env_steps"] > end - window and l.get("episodes", 1) > 0]
    total = sum(l.get("episodes", 1) for l in recent)
    return sum(value(l) * l.get("episodes", 1) for l in recent) / total


def bootstrap(xs, resamples=10_000):
    """The mean of `xs` and its 95 % percentile-bootstrap interval, `(mean, lo, hi)`."""
    rng = random.Random(0)
    means = sorted(sum(rng.choice(xs) for _ in xs) / len(xs) for _ in range(resamples))
    lo, hi = means[int(0.025 * resamples)], means[int(0.975 * resamples) - 1]
    return sum(xs) / len(xs), lo, hi


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("values", nargs="+", help="one value per seed, or run directories with --last")
    p.add_argument("--last", action="store_true", help="the values are run directories")
    p.add_argument("--kind", default="eval")
    p.add_argument("--metric", default="return_mean")
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--window", type=int, default=None, help="average over the last N env steps")
    p.add_argument("--resamples", type=int, default=10_000)
    a = p.parse_args()
    xs = (
        [last_value(r, a.kind, a.metric, a.index, a.window) for r in a.values]
        if a.last
        else [float(v) for v in a.values]
    )
    mean, lo, hi = bootstrap(xs, a.resamples)
    print(f"n {len(xs)}  mean {mean:.4g}  95% bootstrap [{lo:.4g}, {hi:.4g}]  "
          f"values {', '.join(f'{x:.4g}' for x in xs)}")


if __name__ == "__main__":
    main()
