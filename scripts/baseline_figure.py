#!/usr/bin/env python3
"""One map's baselines as a table of seeds and a figure, as docs/results.md shows them.

    scripts/baseline_figure.py table "SO2-MADT fine-tuned=runs/eval-ft-so2-*.json" ... > T.csv
    scripts/baseline_figure.py svg T.csv --title "smac:2s3z" > T.svg

`table` reads `so2-madt evaluate --json` reports, one per seed, grouped under each label
(`LABEL=GLOB`, in the order given), and writes one CSV row per report: the label, the file's
name, and its win rate, return and costs. `svg` draws each label's held-out win rate from such
a CSV: its seeds as dots, their mean as a bar, and the 95 % percentile-bootstrap interval of
the mean over the seeds (`bootstrap_ci.py`'s) as a whisker. Standard library only: no
plotting package, no font.
"""
import argparse
import csv
import glob
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bootstrap_ci import bootstrap  # noqa: E402

FIELDS = ["learner", "report", "win_rate", "return_mean", "within_budget", "costs"]


def table(groups):
    out = csv.writer(sys.stdout, lineterminator="\n")
    out.writerow(FIELDS)
    for group in groups:
        label, _, pattern = group.partition("=")
        files = sorted(glob.glob(pattern))
        if not label or not files:
            sys.exit(f"{group!r}: want LABEL=GLOB matching evaluate reports")
        for f in files:
            r = json.loads(Path(f).read_text().splitlines()[-1])
            costs = " ".join(f"{k}={v:.4g}" for k, v in r["cost_mean"])
            out.writerow([label, Path(f).name, r["win_rate"], f"{r['return_mean']:.4f}",
                          r["within_budget"], costs])


def svg(path, title):
    groups = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            groups.setdefault(row["learner"], []).append(float(row["win_rate"]))
    if not groups:
        sys.exit(f"{path}: no rows")
    bar, gap, left, top, height = 44, 26, 70, 40, 260
    width = left + len(groups) * (bar + gap) + 120
    y = lambda v: top + height * (1.0 - v)
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{top + height + 150}" '
        'font-family="sans-serif" font-size="11">',
        f'<text x="{left}" y="20" font-size="13">{title}: held-out greedy win rate '
        '(mean, 95 % bootstrap interval, seeds)</text>',
    ]
    for v in [0.0, 0.25, 0.5, 0.75, 1.0]:
        parts.append(f'<line x1="{left - 4}" x2="{width - 120}" y1="{y(v):.1f}" y2="{y(v):.1f}" '
                     'stroke="#ddd"/>')
        parts.append(f'<text x="{left - 8}" y="{y(v) + 4:.1f}" text-anchor="end">{v:g}</text>')
    for i, (label, xs) in enumerate(groups.items()):
        mean, lo, hi = bootstrap(xs)
        x0 = left + gap / 2 + i * (bar + gap)
        cx = x0 + bar / 2
        parts.append(f'<rect x="{x0:.1f}" y="{y(mean):.1f}" width="{bar}" '
                     f'height="{height * mean:.1f}" fill="#8fb3d9"/>')
        parts.append(f'<line x1="{cx:.1f}" x2="{cx:.1f}" y1="{y(lo):.1f}" y2="{y(hi):.1f}" '
                     'stroke="black" stroke-width="1.5"/>')
        for v in (lo, hi):
            parts.append(f'<line x1="{cx - 6:.1f}" x2="{cx + 6:.1f}" y1="{y(v):.1f}" '
                         f'y2="{y(v):.1f}" stroke="black" stroke-width="1.5"/>')
        for k, v in enumerate(xs):
            dx = (k - (len(xs) - 1) / 2) * 5
            parts.append(f'<circle cx="{cx + dx:.1f}" cy="{y(v):.1f}" r="2.5" fill="#c0392b"/>')
        parts.append(f'<text transform="translate({cx + 4:.1f},{top + height + 10}) rotate(45)">'
                     f'{label} ({mean:.2f})</text>')
    parts.append("</svg>")
    print("\n".join(parts))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("table", help="evaluate reports -> CSV")
    t.add_argument("groups", nargs="+", metavar="LABEL=GLOB")
    s = sub.add_parser("svg", help="CSV -> SVG")
    s.add_argument("csv")
    s.add_argument("--title", default="")
    a = p.parse_args()
    if a.command == "table":
        table(a.groups)
    else:
        svg(a.csv, a.title)


if __name__ == "__main__":
    main()
